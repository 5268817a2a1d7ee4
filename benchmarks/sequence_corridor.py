"""The sequence layer on real CNN/handcrafted outputs: corridor, HOG + CoHOG + CALC + NetVLAD.

Data: ../shared/data/corridor (read in place): ``precomputed/<Technique>.npy`` are VPR-Bench's
(111 queries x 111 references) similarity matrices, ``ground_truth.json`` the correct references
per query (+-2 frames). Every method replays the 111 queries one at a time through its online
object (``service.vpr.sequence.replay``); metrics from ``service.vpr.metrics`` (both AUC
conventions, named ``auc_vprbench`` and ``auc`` = standard).

Sections: single frame; SIC per technique (thesis K=200 F=20 W=1, Table 5.2's F=25 W=3 with and
without refinement, tuned F=25 W=1); MuSIC over the four with every choice rule and both confidences;
A-MuSIC (thesis preset, constructor defaults, tuned preset, a small grid over F, E, W and the error)
with technique runs against MuSIC's; MPF; SeqSLAM per technique; A-MuSIC under latency budgets using
VPR-Bench's stored per-image costs; the reliability flag's precision.

    python benchmarks/sequence_corridor.py            # prints tables, writes the JSON
    python benchmarks/sequence_corridor.py --data /path/to/corridor

Writes benchmarks/results/sequence_corridor.json.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from service.vpr.sequence import (MPF, SIC, AMuSIC, MuSIC, SeqSLAM, from_matrices,  # noqa: E402
                                  replay)
from service.vpr.sequence.a_music import PRESETS as A_PRESETS  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECHNIQUES = ("HOG", "CoHOG", "CALC", "NetVLAD")
DEFAULT_DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "corridor"
KEYS = ("recall_at_1", "recall_at_5", "recall_at_10", "auc_vprbench", "auc", "ep")


def load(data: Path):
    mats = {t: np.load(data / "precomputed" / f"{t}.npy") for t in TECHNIQUES}
    gt = GroundTruth.from_json(data / "ground_truth.json")
    timings = json.loads((data / "precomputed" / "timings.json").read_text())
    costs = {t: 1e3 * (timings[t]["encode_seconds_per_image"] + timings[t]["match_seconds_per_query"])
             for t in TECHNIQUES}
    return mats, gt, costs


def run(method, mats, gt, evidence=None) -> dict:
    q = next(iter(mats.values())).shape[0]
    r = replay(method, from_matrices(mats), q, evidence=evidence)
    ok = gt.correct_mask(r.matches[:, None])[:, 0]
    rel = r.reliable
    out = {k: round(float(v), 4) for k, v in r.evaluate(gt).items() if v is not None}
    out.update(technique_runs=r.technique_runs, reselections=r.reselections,
               overhead_ms_per_query=round(r.overhead_ms_per_query, 4),
               reliable_coverage=round(float(rel.mean()), 4),
               reliable_precision=round(float(ok[rel].mean()), 4) if rel.any() else None,
               chosen={t: r.techniques.count(t) for t in sorted(set(r.techniques))},
               runs_per_technique=r.runs_per_technique)
    return out


def line(name: str, m: dict, extra: str = "") -> str:
    vals = " ".join(f"{m.get(k, float('nan')):6.3f}" for k in KEYS)
    return f"{name:48s} {vals} {extra}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sequence_corridor.json")
    args = ap.parse_args()
    if not (args.data / "precomputed").is_dir():
        raise SystemExit(f"corridor data not found at {args.data} (reads ../shared/data in place)")
    mats, gt, costs = load(args.data)
    n = next(iter(mats.values())).shape[1]
    res: dict = {"data": str(args.data), "techniques": list(TECHNIQUES), "costs_ms": costs}
    header = f"{'method':48s} " + " ".join(f"{k.replace('recall_at_', 'R@')[:6]:>6s}" for k in KEYS)

    print(header)
    res["single"] = {}
    for t in TECHNIQUES:
        m = {k: round(float(v), 4) for k, v in evaluate_similarity(mats[t], gt).items() if v is not None}
        res["single"][t] = m
        print(line(f"single {t}", m))

    sic_cfgs = {"thesis K200 F20 W1 conf=theta": dict(k=200, f=20, w=1, confidence="theta"),
                "table5.2 K200 F25 W3 conf=theta": dict(k=200, f=25, w=3, confidence="theta"),
                "table5.2 K200 F25 W3 refine conf=theta": dict(k=200, f=25, w=3, refine=True, confidence="theta"),
                "tuned K200 F25 W1 conf=score": dict(k=200, f=25, w=1)}
    res["sic"] = {}
    for cfg, kw in sic_cfgs.items():
        for t in TECHNIQUES:
            m = run(SIC(t, n, **kw), mats, gt)
            res["sic"][f"{t} {cfg}"] = m
            print(line(f"SIC {t} {cfg}", m))

    res["music"] = {}
    for (f, w), rule, conf in itertools.product([(20, 1), (25, 1), (25, 3)],
                                                ["theta", "standing", "margin", "zmargin"],
                                                ["theta", "score"]):
        m = run(MuSIC(TECHNIQUES, n, k=200, f=f, w=w, rule=rule, confidence=conf), mats, gt)
        name = f"F{f} W{w} rule={rule} conf={conf}"
        res["music"][name] = m
        print(line(f"MuSIC {name}", m, f"chosen={m['chosen']}"))
    music_runs = res["music"]["F25 W1 rule=zmargin conf=theta"]["technique_runs"]

    res["a_music"] = {}
    cfgs = {"preset thesis (Table 5.2, rule theta, error theta)": A_PRESETS["thesis"],
            "constructor defaults (Table 5.2, rule zmargin, error theta)": {},
            "preset tuned (deprecated alias of the defaults)": A_PRESETS["tuned"]}
    for name, kw in cfgs.items():
        m = run(AMuSIC(TECHNIQUES, n, **kw), mats, gt)
        m["runs_vs_music"] = round(m["technique_runs"] / music_runs, 4)
        res["a_music"][name] = m
        print(line(f"A-MuSIC {name[:40]}", m, f"runs={m['technique_runs']} ({m['runs_vs_music']:.0%} of MuSIC)"
                   f" resel={m['reselections']}"))
    res["a_music_grid"] = []
    for f, e, w, err in itertools.product([10, 15, 20, 25], [0.5, 0.7], [1, 3], ["theta", "current"]):
        m = run(AMuSIC(TECHNIQUES, n, k=200, f=f, e=e, w=w, error=err), mats, gt)
        m.update(f=f, e=e, w=w, error=err, runs_vs_music=round(m["technique_runs"] / music_runs, 4))
        res["a_music_grid"].append(m)
    print(f"A-MuSIC grid (rule zmargin, P 0.01), runs relative to MuSIC's {music_runs}:")
    for m in res["a_music_grid"]:
        print(line(f"  F{m['f']} E{m['e']} W{m['w']} error={m['error']}", m,
                   f"runs {m['runs_vs_music']:.0%} resel={m['reselections']}"))

    res["mpf"] = run(MPF(TECHNIQUES, n), mats, gt)
    print(line("MPF (seq_len 20, jumps 0..5)", res["mpf"]))
    res["seqslam"] = {}
    for t in TECHNIQUES:
        m = run(SeqSLAM(t, n), mats, gt)
        res["seqslam"][t] = m
        print(line(f"SeqSLAM {t} (ds 10, v 0.8..1.2, R 10)", m))

    res["budget"] = {}
    print("A-MuSIC (tuned) under a per-frame budget; costs (ms, VPR-Bench encode+match):",
          {t: round(c, 1) for t, c in costs.items()})
    for budget in (None, 3000.0, 200.0, 60.0):
        a = AMuSIC(TECHNIQUES, n, costs=costs, budget_ms=budget, **A_PRESETS["tuned"])
        m = run(a, mats, gt)
        q = gt.n_queries
        steady_cost = sum(costs[t] for t in a.active)
        m.update(budget_ms=budget, final_active=list(a.active), steady_cost_ms=round(steady_cost, 1),
                 mean_cost_ms=round(sum(costs[t] * k for t, k in m["runs_per_technique"].items()) / q, 1))
        res["budget"][str(budget)] = m
        print(line(f"  budget {budget}", m, f"active={a.active} steady {steady_cost:.0f} ms, "
                                              f"mean {m['mean_cost_ms']:.0f} ms/frame"))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(with_cpu(res), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
