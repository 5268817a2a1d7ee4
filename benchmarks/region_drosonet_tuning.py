"""RegionDrosoNet's parameters chosen on the Nordland tuning block, then reported on the validation block.

Tuning block: places 0..999 (winter vs summer, tolerance 1); validation block: 1000..1999. For each
training configuration (epochs, grid layout, Z = nets per region) one ensemble is fitted and scored
at several vote temperatures (the temperature changes only the vote, not the training).

    python benchmarks/region_drosonet_tuning.py --start 0          # the tuning grid
    python benchmarks/region_drosonet_tuning.py --start 1000 --only default,thesis   # validation

Writes benchmarks/results/region_drosonet_tuning_<start>.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import block  # noqa: E402

from service.vpr.evaluation import fit_and_score, score_fitted  # noqa: E402
from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

FULL = [[1, 1], [1, 4], [4, 1], [2, 4], [4, 2], [4, 4]]
NO14 = [[1, 1], [4, 1], [2, 4], [4, 2], [4, 4]]
CONFIGS = {  # name -> training parameters (lr 1e-2 unless given)
    "thesis": {"grids": FULL, "nets_per_region": 2, "epochs": 200, "lr": 1e-3},
    "e60 full z2": {"grids": FULL, "nets_per_region": 2, "epochs": 60, "lr": 1e-2},
    "e200 full z2": {"grids": FULL, "nets_per_region": 2, "epochs": 200, "lr": 1e-2},
    "e60 no14 z2": {"grids": NO14, "nets_per_region": 2, "epochs": 60, "lr": 1e-2},
    "e60 full z4": {"grids": FULL, "nets_per_region": 4, "epochs": 60, "lr": 1e-2},
    "e200 no14 z4": {"grids": NO14, "nets_per_region": 4, "epochs": 200, "lr": 1e-2},
    "e120 no14 z4": {"grids": NO14, "nets_per_region": 4, "epochs": 120, "lr": 1e-2},
    "e120 no14 z2": {"grids": NO14, "nets_per_region": 2, "epochs": 120, "lr": 1e-2},
    "e200 no14 z2": {"grids": NO14, "nets_per_region": 2, "epochs": 200, "lr": 1e-2},
    "e120 full z2": {"grids": FULL, "nets_per_region": 2, "epochs": 120, "lr": 1e-2},
}
TEMPERATURES = (1.0, 0.5, 0.33, 0.25)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--only", default="", help="comma-separated config names (default: all)")
    ap.add_argument("--temperatures", default=",".join(map(str, TEMPERATURES)))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    refs, queries = block(args.start, args.count)
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    names = [n for n in args.only.split(",") if n] or list(CONFIGS)
    temps = [float(t) for t in args.temperatures.split(",")]
    out_path = REPO / "benchmarks" / "results" / f"region_drosonet_tuning_{args.start}.json"
    doc = json.loads(out_path.read_text()) if out_path.exists() else {"runs": {}}
    doc.update(block=f"nordland {args.start}..{args.start + args.count - 1}, winter vs summer, tol 1",
               command="python benchmarks/region_drosonet_tuning.py " + " ".join(sys.argv[1:]))
    for name in names:
        params = dict(CONFIGS[name])
        load = os.getloadavg()[0]
        run = fit_and_score("region_drosonet", refs, queries, seed=args.seed, params=params)
        tech = run.technique
        for t in temps:
            tech.vote_temperature = t
            r = score_fitted("region_drosonet", tech, queries, run.fit_seconds)
            m = evaluate_similarity(r.similarity, gt)
            row = {"recall_at_1": m["recall_at_1"], "auc_vprbench": m["auc_vprbench"], "auc": m["auc"],
                   "ms_per_query": r.ms_per_query, "fit_seconds": run.fit_seconds, "load_avg_1m": load,
                   "params": {**params, "vote_temperature": t}}
            doc["runs"][f"{name} T{t:g}"] = row
            print(f"[{time.strftime('%H:%M:%S')}] {name:14s} T={t:<5g} R@1 {m['recall_at_1']:.3f} "
                  f"aucVB {m['auc_vprbench']:.3f} auc {m['auc']:.3f} fit {run.fit_seconds:6.1f}s "
                  f"{r.ms_per_query:.2f} ms (load {load:.1f})", flush=True)
        out_path.write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
