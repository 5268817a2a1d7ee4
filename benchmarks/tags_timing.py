"""Single-query time of droso_tags, RegionDrosoNet, HOG and SAD at N = 1000, interleaved so load drift cancels.

    nice -n 10 python benchmarks/tags_timing.py [--queries 60]

On a shared machine, techniques timed one after another see different loads (two runs of the same
technique in benchmarks/tags_nordland.py differed 13x). Here every query is scored by every technique
in turn, in a rotating order, and the medians and their ratios to SAD are reported. Timing is
``score(image)`` (decoded image to similarity vector, pre-processing included, thesis ch. 4.3.2) on
one thread. RegionDrosoNet is fitted with one epoch: its match cost does not depend on the weights.
Maps: Nordland summer 1000..1999; queries: winter 1000..1999. Writes benchmarks/results/tags_timing.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from service.vpr.datasets import load_traversal
from service.vpr.techniques import make_technique
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
TECHNIQUES = {"droso_tags": {}, "region_drosonet": {"epochs": 1}, "hog": {}, "sad": {}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=60)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    os.environ["VPRLOC_THREADS"] = "1"
    _, summer = load_traversal(DATA / "nordland" / "summer")
    _, winter = load_traversal(DATA / "nordland" / "winter")
    refs, queries = summer[1000:2000], winter[1000:1000 + args.queries]
    techs = {name: make_technique(name, **p).fit(refs) for name, p in TECHNIQUES.items()}
    for tech in techs.values():
        tech.score(queries[0])  # warm-up: compiled kernels, caches
    times: dict[str, list[float]] = {name: [] for name in techs}
    names = list(techs)
    for i, image in enumerate(queries):
        for name in names[i % len(names):] + names[:i % len(names)]:
            t = time.perf_counter()
            techs[name].score(image)
            times[name].append((time.perf_counter() - t) * 1e3)
    med = {name: float(np.median(v)) for name, v in times.items()}
    doc = {"n_places": 1000, "queries": args.queries, "threads": 1, "load_avg_1m": os.getloadavg()[0],
           "median_ms": med, "ratio_to_sad": {n: m / med["sad"] for n, m in med.items()},
           "ratio_to_region_drosonet": {n: m / med["region_drosonet"] for n, m in med.items()}}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tags_timing.json").write_text(json.dumps(with_cpu(doc), indent=1))
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
