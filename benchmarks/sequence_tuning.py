"""The sequence layer's defaults, chosen by a small grid on the Nordland tuning block.

Tuning block: places 0..999 of ../shared/data/nordland (winter queries, summer map, tolerance 1);
the grid never reads the validation block (1000..1999). Techniques: RegionDrosoNet (its default),
HOG and SAD, from the matrix cache of ``quality_cache.py``. Grids:

- SIC and MuSIC (one engine, one default): F, W, the choice rule and the confidence;
- A-MuSIC: F, W, E, the error and the choice rule (P = 0.01, Table 5.2);
- the reliability flag: how many agreeing frames in a row, and the tolerance.

Selection: SIC/MuSIC by the sum of MuSIC's R@1 and the mean R@1 of SIC over the three techniques;
A-MuSIC by R@1 among the settings that run at most half of MuSIC's technique evaluations (the
issue's target), ties by standard AUC. Prints the grid and the winners, writes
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

TECHS = ("region_drosonet", "hog", "sad")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--rdn-params", default="{}", help="JSON parameters of region_drosonet")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: sic,amusic,reliable")
    args = ap.parse_args()
    if args.start < 1000 and args.start + args.count > 1000:
        raise SystemExit("the grid reads the tuning block only (places 0..999)")
    skip = set(args.skip.split(","))
    rdn = json.loads(args.rdn_params)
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
        res.update({k: v for k, v in old.items() if k in ("sic_music", "a_music", "reliable") and k.split("_")[0] in skip})
    say = lambda s: print(f"[{time.strftime('%H:%M:%S')}] {s}", flush=True)  # noqa: E731
    if "sic" not in skip:
        res["sic_music"] = []
        for f, w, (rule, conf) in itertools.product(
                [10, 20, 25, 30, 40], [1, 2, 3],
                [("theta", "theta"), ("zmargin", "score"), ("zmargin", "theta"), ("margin", "score"),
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
        best = max(res["sic_music"], key=lambda r: (r["objective"], r["music"]["auc"]))
        res["sic_music_best"] = best["params"]
        say(f"SIC/MuSIC best: {best['params']} objective {best['objective']:.4f}")
        out.write_text(json.dumps(res, indent=1))
    music_runs = len(TECHS) * n
    if "amusic" not in skip:
        res["a_music"] = []
        for f, w, e, err, (rule, conf) in itertools.product(
                [20, 25, 30, 40], [1, 3], [0.5, 0.7], ["theta", "current"],
                [("theta", "theta"), ("zmargin", "score")]):
            kw = dict(k=200, f=f, w=w, e=e, p=0.01, error=err, rule=rule, confidence=conf)
            m = run(AMuSIC(TECHS, n, **kw), mats, gt)
            m["params"] = kw
            m["runs_vs_music"] = round(m["technique_runs"] / music_runs, 4)
            res["a_music"].append(m)
            say(line(f"A F{f} W{w} E{e} {err} {rule}", m, f"runs {m['runs_vs_music']:.0%} resel {m['reselections']}"))
        ok = [m for m in res["a_music"] if m["runs_vs_music"] <= 0.5] or res["a_music"]
        best = max(ok, key=lambda m: (m["recall_at_1"], m["auc"]))
        res["a_music_best"] = best["params"]
        say(f"A-MuSIC best: {best['params']} R@1 {best['recall_at_1']} runs {best['runs_vs_music']}")
        out.write_text(json.dumps(res, indent=1))
    if "reliable" not in skip:
        base = res.get("sic_music_best") or {}
        res["reliable"] = []
        for frames, tol in itertools.product([3, 5, 8, 12], [1, 2]):
            kw = {**base, "reliable_frames": frames, "reliable_tol": tol}
            row = {"params": {"reliable_frames": frames, "reliable_tol": tol},
                   "music": run(MuSIC(TECHS, n, **kw), mats, gt),
                   "sic": {t: run(SIC(t, n, **kw), mats, gt) for t in TECHS}}
            res["reliable"].append(row)
            say(f"reliable frames={frames} tol={tol}: MuSIC precision {row['music']['reliable_precision']} "
                f"coverage {row['music']['reliable_coverage']}; SIC " + ", ".join(
                    f"{t} {r['reliable_precision']}/{r['reliable_coverage']}" for t, r in row["sic"].items()))
        out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
