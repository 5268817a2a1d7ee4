"""RegionDrosoNet training time at N places: the default schedule against the thesis's, same run.

    python benchmarks/drosonet_training.py [--places 1000]

Fits on the Nordland summer traversal (places 1000.. of ../shared/data/nordland) and scores the winter
one (tolerance 1), so time and quality are side by side. Writes benchmarks/results/drosonet_training.json.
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
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import make_technique
from cpu_record import with_cpu  # noqa: E402

DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--places", type=int, default=1000)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    sl = slice(1000, 1000 + args.places)
    refs = load_traversal(DATA / "nordland" / "summer")[1][sl]
    queries = load_traversal(DATA / "nordland" / "winter")[1][sl]
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    out = {"places": args.places, "load_avg_1m_before": os.getloadavg()[0], "cores": os.cpu_count(), "runs": {}}
    for label, params in (("default (lr 1e-2, 60 full-batch epochs)", {}),
                          ("thesis (Adam 1e-3, 200 full-batch epochs)", {"epochs": 200, "lr": 1e-3})):
        tech = make_technique("region_drosonet", seed=0, **params)
        t0 = time.perf_counter()
        tech.fit(refs)
        seconds = time.perf_counter() - t0
        m = evaluate_similarity(tech.score_batch(queries), gt)
        out["runs"][label] = {"fit_seconds": seconds, **{k: m[k] for k in ("recall_at_1", "auc_vprbench", "auc")}}
        print(f"{label:45s} fit {seconds:6.1f} s  R@1 {m['recall_at_1']:.3f}  AUC(VPR-Bench) {m['auc_vprbench']:.3f}"
              f"  AUC(std) {m['auc']:.3f}", flush=True)
    out["load_avg_1m_after"] = os.getloadavg()[0]
    results = Path(__file__).resolve().parent / "results"
    results.mkdir(exist_ok=True)
    (results / "drosonet_training.json").write_text(json.dumps(with_cpu(out), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
