"""The sequence layer's defaults, chosen by a small grid on the Nordland tuning block.

Tuning block: places 0..999 of ../shared/data/nordland (winter queries, summer map, tolerance 1);
the grid never reads the validation block (1000..1999). Techniques: RegionDrosoNet (its default),
HOG and SAD, from the matrix cache of ``quality_cache.py``. Grids:

- SIC and MuSIC (one engine, one default): F, W, the choice rule and the confidence;
- A-MuSIC: F, W, E, P, the error and the choice rule;
- the reliability flag: how many agreeing frames in a row, and the tolerance.

Selection: SIC/MuSIC by the sum of MuSIC's R@1 and the mean R@1 of SIC over the three techniques,
the smallest F within 0.01 of the best (a method keeps F+1 vectors per technique per robot);
A-MuSIC by R@1 among the settings that run at most half of MuSIC's technique evaluations, and
within 0.005 of the best: MuSIC's rule, the fewest runs, then Table 5.2's E and P. Prints the grid and
the winners, writes
benchmarks/results/sequence_tuning.json.

    python benchmarks/sequence_tuning.py
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import technique_run  # noqa: E402
from sequence_corridor import line, run  # noqa: E402

from service.vpr.metrics import GroundTruth  # noqa: E402
from service.vpr.sequence import SIC, AMuSIC, MuSIC  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECHS = ("region_drosonet", "hog", "sad")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--rdn-params", default="", help="JSON parameters of region_drosonet (default: its defaults)")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: sic,amusic,reliable")
    args = ap.parse_args()
    if args.start < 1000 and args.start + args.count > 1000:
        raise SystemExit("the grid reads the tuning block only (places 0..999)")
    skip = set(args.skip.split(","))
    from quality_protocol import rdn_params

    rdn = json.loads(args.rdn_params) if args.rdn_params else rdn_params("default")
    mats = {t: technique_run(t, args.start, args.count, rdn if t == "region_drosonet" else {}).similarity
            for t in TECHS}
    n = args.count
    gt = GroundTruth.from_tolerance(n, n, 1)
    res: dict = {"block": f"nordland {args.start}..{args.start + n - 1}, winter vs summer, tol 1",
                 "techniques": list(TECHS), "region_drosonet_params": rdn,
                 "load_avg_1m_start": os.getloadavg()[0],
                 "command": "python benchmarks/sequence_tuning.py " + " ".join(sys.argv[1:])}
    out = REPO / "benchmarks" / "results" / "sequence_tuning.json"
    if out.exists():
        old = json.loads(out.read_text())
        kept = ("sic_music", "a_music", "reliable")
        res.update({k: v for k, v in old.items() if k in kept and k.split("_")[0] in skip})
    say = lambda s: print(f"[{time.strftime('%H:%M:%S')}] {s}", flush=True)  # noqa: E731
    if "sic" not in skip:
        res["sic_music"] = []
        fw = [(f, 1) for f in (10, 20, 25, 30, 40, 50, 60, 80, 100)] + [
            (f, w) for f in (10, 20, 25, 30, 40) for w in (2, 3)]
        for (f, w), (rule, conf) in itertools.product(
                fw, [("theta", "theta"), ("zmargin", "score"), ("zmargin", "theta"), ("margin", "score"),
                     ("standing", "score")]):
            kw = dict(k=200, f=f, w=w, rule=rule, confidence=conf)
            row = {"params": kw}
            row["music"] = run(MuSIC(TECHS, n, **kw), mats, gt)
            if rule in ("theta", "zmargin") or conf == "score":
                row["sic"] = {t: run(SIC(t, n, **kw), mats, gt) for t in TECHS}
                row["sic_mean_r1"] = sum(r["recall_at_1"] for r in row["sic"].values()) / len(TECHS)
            else:
                row["sic_mean_r1"] = None
            row["objective"] = row["music"]["recall_at_1"] + (row["sic_mean_r1"] or 0.0)
            res["sic_music"].append(row)
            say(line(f"F{f} W{w} {rule}/{conf}", row["music"],
                     f"SIC mean R@1 {row['sic_mean_r1'] if row['sic_mean_r1'] is not None else '-'}"))
        top = max(r["objective"] for r in res["sic_music"])
        near = [r for r in res["sic_music"] if r["objective"] >= top - 0.01]  # within sampling noise
        f_min = min(r["params"]["f"] for r in near)  # the smallest F there (state: F+1 vectors per technique)
        best = max((r for r in near if r["params"]["f"] == f_min), key=lambda r: (r["objective"], r["music"]["auc"]))
        res["sic_music_best"] = best["params"]
        say(f"SIC/MuSIC best: {best['params']} objective {best['objective']:.4f}")
        out.write_text(json.dumps(with_cpu(res), indent=1))
    music_runs = len(TECHS) * n
    if "amusic" not in skip:
        res["a_music"] = []
        fw = [(f, 1) for f in (20, 25, 30, 40, 50, 60, 80, 100)] + [(25, 3)]
        for (f, w), e, err, (rule, conf), p in itertools.product(
                fw, [0.3, 0.5, 0.7], ["theta", "current"], [("theta", "theta"), ("zmargin", "score")],
                [0.01, 0.05]):
            kw = dict(k=200, f=f, w=w, e=e, p=p, error=err, rule=rule, confidence=conf)
            m = run(AMuSIC(TECHS, n, **kw), mats, gt)
            m["params"] = kw
            m["runs_vs_music"] = round(m["technique_runs"] / music_runs, 4)
            res["a_music"].append(m)
            say(line(f"A F{f} W{w} E{e} {err} {rule}", m, f"runs {m['runs_vs_music']:.0%} resel {m['reselections']}"))
        ok = [m for m in res["a_music"] if m["runs_vs_music"] <= 0.5] or res["a_music"]
        top = max(m["recall_at_1"] for m in ok)
        # within 0.005 (five frames) of the best, prefer MuSIC's rule, the fewest runs, Table 5.2's E and P
        near = [m for m in ok if m["recall_at_1"] >= top - 0.005]
        best = max(near, key=lambda m: (m["params"]["rule"] == res.get("sic_music_best", {}).get("rule"),
                                        -m["runs_vs_music"], m["params"]["e"] == 0.7, m["params"]["p"] == 0.01,
                                        m["recall_at_1"]))
        res["a_music_best"] = best["params"]
        say(f"A-MuSIC best: {best['params']} R@1 {best['recall_at_1']} runs {best['runs_vs_music']}")
        out.write_text(json.dumps(with_cpu(res), indent=1))
    if "reliable" not in skip:
        base = res.get("sic_music_best") or {}
        res["reliable"] = []
        combos = [("agree", fr, tol, 2.0) for fr in (3, 5, 8, 12, 20) for tol in (1, 2)] + [
            ("agree+standing", fr, 2, th) for fr in (3, 5, 8) for th in (1.0, 2.0, 3.0, 4.0)]
        for rule, frames, tol, th in combos:
            kw = {**base, "reliable_rule": rule, "reliable_frames": frames, "reliable_tol": tol,
                  "reliable_threshold": th}
            row = {"params": {k: kw[k] for k in ("reliable_rule", "reliable_frames", "reliable_tol",
                                                 "reliable_threshold")},
                   "music": run(MuSIC(TECHS, n, **kw), mats, gt),
                   "sic": {t: run(SIC(t, n, **kw), mats, gt) for t in TECHS}}
            precs = [row["music"]["reliable_precision"]] + [r["reliable_precision"] for r in row["sic"].values()]
            covs = [row["music"]["reliable_coverage"]] + [r["reliable_coverage"] for r in row["sic"].values()]
            row["min_precision"] = min(p if p is not None else 0.0 for p in precs)
            row["mean_coverage"] = sum(covs) / len(covs)
            res["reliable"].append(row)
            mu = row["music"]
            say(f"reliable {row['params']}: min precision {row['min_precision']:.4f}, mean coverage "
                f"{row['mean_coverage']:.3f}; MuSIC {mu['reliable_precision']}/{mu['reliable_coverage']}; "
                + ", ".join(f"{t} {r['reliable_precision']}/{r['reliable_coverage']}" for t, r in row["sic"].items()))
        ok = [r for r in res["reliable"] if r["min_precision"] >= 0.99] or res["reliable"]
        best = max(ok, key=lambda r: (r["mean_coverage"], r["min_precision"]))
        res["reliable_best"] = best["params"]
        say(f"reliable best (precision >= 0.99 for MuSIC and every SIC, most coverage): {best['params']}")
        out.write_text(json.dumps(with_cpu(res), indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
