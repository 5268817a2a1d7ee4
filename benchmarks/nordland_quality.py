"""Quality on the thesis's key benchmark: Nordland dev block, summer reference, winter query, tolerance 1.

    python benchmarks/nordland_quality.py [--start 1000 --count 1000] [--no-cohog]

One run, every method side by side: the DrosoNet family (RegionDrosoNet with our default schedule and
with the thesis's, Voting-32, DrosoNet), the baselines (HOG, CoHOG, SAD), and the sequence layer over
them (SIC per technique, MuSIC, A-MuSIC with the defaults and the thesis preset, A-MuSIC under two
latency budgets, MPF, SeqSLAM). Prints a table next to the thesis's published figures and writes
benchmarks/results/nordland_quality.json. Reads ../shared/data/nordland in place.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from service.vpr.datasets import load_traversal
from service.vpr.evaluation import evaluate_methods, fit_and_score
from service.vpr.metrics import GroundTruth
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
THESIS = {  # published figures (thesis ch. 4.4, Nordland Winter, full-resolution frames, VPR-Bench AUC)
    "region_drosonet": {"auc_vprbench": 0.94, "ms": 9.0},
    "voting": {"ms": 3.0},
    "drosonet": {"ms": 1.0},
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--start", type=int, default=1000)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--no-cohog", action="store_true", help="skip CoHOG (about 0.5 s per query at N=1000)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    sl = slice(args.start, args.start + args.count)
    _, refs = load_traversal(DATA / "nordland" / "summer")
    _, queries = load_traversal(DATA / "nordland" / "winter")
    refs, queries = refs[sl], queries[sl]
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    say = lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)  # noqa: E731

    techniques = ["region_drosonet", "voting", "drosonet", "hog", "sad"] + ([] if args.no_cohog else ["cohog"])
    runs = {t: fit_and_score(t, refs, queries, seed=args.seed, progress=say) for t in techniques}
    thesis_run = fit_and_score("region_drosonet", refs, queries, seed=args.seed,
                               params={"epochs": 200, "lr": 1e-3}, progress=say)
    runs["region_drosonet_thesis_schedule"] = thesis_run

    live = ["region_drosonet", "hog", "sad"] + ([] if args.no_cohog else ["cohog"])
    ts = ",".join(live)
    budgets = (5.0, 20.0)
    methods = (["region_drosonet", "region_drosonet_thesis_schedule", "voting", "drosonet"] + live[1:]
               + [f"sic({t})" for t in live]
               + [f"sic({t};preset=thesis)" for t in ("region_drosonet", "hog")]
               + [f"music({ts})", f"music({ts};preset=thesis)",
                  f"a_music({ts})", f"a_music({ts};preset=thesis)"]
               + [f"a_music({ts};budget_ms={b:g})" for b in budgets]
               + [f"mpf({ts})", "seqslam(sad)"])
    results = evaluate_methods(methods, runs, gt, progress=say)
    table = {m: r.to_dict(per_query=False) for m, r in results.items()}
    doc = {"data": f"nordland winter vs summer, places {args.start}..{args.start + args.count - 1}, tolerance 1",
           "load_avg_1m": os.getloadavg()[0], "seed": args.seed, "thesis": THESIS, "methods": table}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "nordland_quality.json").write_text(json.dumps(with_cpu(doc), indent=1))
    cols = ["recall_at_1", "recall_at_5", "auc_vprbench", "auc", "ep", "ms_per_query", "fit_seconds", "technique_runs"]
    print(f"{'method':58s} " + " ".join(f"{c[:12]:>12s}" for c in cols))
    for m, r in table.items():
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append(f"{'-':>12s}" if v is None else f"{v:12d}" if isinstance(v, int) else f"{v:12.3f}")
        print(f"{m:58s} " + " ".join(cells))
    print("thesis (Nordland Winter, full-resolution frames): RegionDrosoNet AUC 0.94 (VPR-Bench), 9 ms on a 12900K")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
