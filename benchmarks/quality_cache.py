"""Similarity matrices of the Nordland blocks, computed once and kept in a cache directory.

The quality protocol (``quality_protocol.py``) and the tuning grids read every technique's (Q, N)
similarity matrix of a block from here, so that a sequence method or a vote parameter can be
measured without re-fitting. A cache entry is keyed by technique, its parameters, the block and the
seed; it holds the matrix, the median single-query time, the fit time and the machine load at the
time. Nordland is read in place from ``../shared/data`` (``VPRLOC_SHARED_DATA``).

    python benchmarks/quality_cache.py hog sad region_drosonet --start 0 --count 1000
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.vpr.datasets import load_traversal  # noqa: E402
from service.vpr.evaluation import TechniqueRun, fit_and_score  # noqa: E402

DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "nordland"
CACHE = Path(os.environ.get("VPRLOC_QUALITY_CACHE", "/tmp/vprloc_quality_cache"))
_BLOCKS: dict[tuple[int, int], tuple[list, list]] = {}


def block(start: int, count: int) -> tuple[list, list]:
    """(references, queries): summer and winter frames ``start .. start + count - 1``."""
    key = (start, count)
    if key not in _BLOCKS:
        _, refs = load_traversal(DATA / "summer")
        _, queries = load_traversal(DATA / "winter")
        _BLOCKS[key] = (refs[start:start + count], queries[start:start + count])
    return _BLOCKS[key]


def _key(name: str, params: Mapping[str, Any], start: int, count: int, seed: int) -> str:
    text = json.dumps({"t": name, "p": dict(params), "s": start, "c": count, "seed": seed}, sort_keys=True)
    return f"{name}_{start}_{count}_{hashlib.sha1(text.encode()).hexdigest()[:10]}"


def technique_run(name: str, start: int, count: int, params: Mapping[str, Any] | None = None,
                  seed: int = 0, cache: Path = CACHE, say=print, keep: bool = False) -> TechniqueRun:
    """The cached run of one technique on one block (fitted and scored when missing).

    ``keep=True`` also returns the fitted technique (it is not cached; a cached run is re-fitted)."""
    params = dict(params or {})
    cache.mkdir(parents=True, exist_ok=True)
    key = _key(name, params, start, count, seed)
    npz, meta = cache / f"{key}.npy", cache / f"{key}.json"
    if npz.exists() and meta.exists() and not keep:
        m = json.loads(meta.read_text())
        return TechniqueRun(name, np.load(npz), m["ms_per_query"], m["fit_seconds"], m["model_bytes"])
    refs, queries = block(start, count)
    load = os.getloadavg()[0]
    run = fit_and_score(name, refs, queries, seed=seed, params=params,
                        progress=lambda msg: None)
    np.save(npz, run.similarity.astype(np.float32))
    meta.write_text(json.dumps({"technique": name, "params": params, "start": start, "count": count,
                                "seed": seed, "ms_per_query": run.ms_per_query,
                                "fit_seconds": run.fit_seconds, "model_bytes": run.model_bytes,
                                "load_avg_1m": load, "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}))
    say(f"[{time.strftime('%H:%M:%S')}] {name} {params} block {start}+{count}: fit {run.fit_seconds:.1f}s, "
        f"{run.ms_per_query:.2f} ms/query (load {load:.1f})")
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("techniques", nargs="+")
    ap.add_argument("--start", type=int, nargs="+", default=[0, 1000])
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--params", default="{}", help="JSON parameters of the technique(s)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    for start in args.start:
        for t in args.techniques:
            technique_run(t, start, args.count, json.loads(args.params))


if __name__ == "__main__":
    main()
