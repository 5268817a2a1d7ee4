"""DrosoNet tags (thesis ch. 6.2.1) against RegionDrosoNet, HOG and SAD on Nordland, winter vs summer, tolerance 1.

    nice -n 10 python benchmarks/tags_nordland.py

1. Tuning block (places 0..999): every ``droso_tags`` configuration of the grid (projections per region
   Z, centring) is fitted and scored; the one with the best R@1 whose packed code fits the memory
   target (<= 3 000 bytes per place, i.e. <= 300 MB at 100 000 places) is chosen.
2. Validation block (places 1000..1999): the chosen tags and the default tags against RegionDrosoNet,
   HOG and SAD, single frame and under SIC and A-MuSIC (the sequence layer's tuned presets).

Writes benchmarks/results/tags_nordland.json. Reads ../shared/data/nordland in place.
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
from service.vpr.search import packed_width
from service.vpr.techniques import droso, droso_tags, hog, sad  # noqa: F401  (loaded up front)
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
GRID = [{"nets_per_region": z, "centering": c} for z in (1, 2, 4, 8) for c in (False, True)]
BYTES_PER_PLACE_BUDGET = 3000
COLS = ("recall_at_1", "recall_at_5", "auc", "auc_vprbench", "ms_per_query", "fit_seconds", "model_bytes")


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def block(refs, queries, start: int, count: int = 1000):
    sl = slice(start, start + count)
    return refs[sl], queries[sl], GroundTruth.from_tolerance(count, count, 1)


def row(result) -> dict:
    d = result.to_dict(per_query=False)
    return {c: d.get(c) for c in (*COLS, "overhead_ms_per_query") if d.get(c) is not None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    _, summer = load_traversal(DATA / "nordland" / "summer")
    _, winter = load_traversal(DATA / "nordland" / "winter")

    refs, queries, gt = block(summer, winter, 0)
    tuning = []
    for params in GRID:
        run = fit_and_score("droso_tags", refs, queries, seed=args.seed, params=params)
        metrics = row(evaluate_methods(["droso_tags"], {"droso_tags": run}, gt)["droso_tags"])
        n_bits = 41 * params["nets_per_region"] * 192
        tuning.append({"params": params, "bytes_per_place": packed_width(n_bits), **metrics})
        say(f"tuning {params}: R@1 {metrics['recall_at_1']:.3f} AUC {metrics['auc']:.3f}")
    fits = [t for t in tuning if t["bytes_per_place"] <= BYTES_PER_PLACE_BUDGET]
    chosen = max(fits, key=lambda t: (t["recall_at_1"], t["auc"]))["params"]
    say(f"chosen on places 0..999: {chosen}")

    refs, queries, gt = block(summer, winter, 1000)
    runs = {"droso_tags": fit_and_score("droso_tags", refs, queries, seed=args.seed, params=chosen, progress=say),
            "droso_tags_default": fit_and_score("droso_tags", refs, queries, seed=args.seed, progress=say)}
    for name in ("region_drosonet", "hog", "sad"):
        runs[name] = fit_and_score(name, refs, queries, seed=args.seed, progress=say)
    methods = (list(runs)
               + [f"sic({t};preset=tuned)" for t in ("droso_tags", "region_drosonet", "hog", "sad")]
               + ["a_music(droso_tags,hog,sad;preset=tuned)", "a_music(region_drosonet,hog,sad;preset=tuned)",
                  "a_music(droso_tags,region_drosonet,hog,sad;preset=tuned)"])
    results = evaluate_methods(methods, runs, gt, progress=say)
    table = {m: row(r) for m, r in results.items()}
    doc = {
        "data": "nordland winter (query) vs summer (reference), tolerance 1; tuned on places 0..999, "
                "reported on 1000..1999",
        "load_avg_1m": os.getloadavg()[0], "seed": args.seed, "torch_threads": 1,
        "tuning": {"grid": tuning, "rule": f"best R@1 with <= {BYTES_PER_PLACE_BUDGET} bytes per place",
                   "chosen": chosen},
        "validation": table,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tags_nordland.json").write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"{'method':58s} " + " ".join(f"{c[:12]:>12s}" for c in COLS))
    for m, r in table.items():
        cells = [f"{r[c]:12.3f}" if isinstance(r.get(c), float) else f"{r.get(c, ''):>12}" for c in COLS]
        print(f"{m:58s} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
