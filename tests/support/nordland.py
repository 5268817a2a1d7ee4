"""A slice of the Nordland validation block for quality tests, scored once per test session.

The slice is places 1000..1499 of ../shared/data/nordland (winter queries against the summer map,
frame-aligned, tolerance 1): inside the validation block, where no default was chosen. The
techniques are fitted with their defaults (seed 0) and timed one query at a time, interleaved, so
that a time ratio compares them under the same load. Skips when the data is absent.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from tests.support import shared_data

SLICE = (1000, 500)
TOLERANCE = 1


@dataclass(frozen=True)
class Scored:
    similarity: dict[str, np.ndarray]   # technique -> (Q, N) float32
    ms_per_query: dict[str, float]      # median single-query time, interleaved across techniques
    gt: object                           # service.vpr.metrics.GroundTruth


@functools.lru_cache(maxsize=2)
def _scored(techniques: tuple[str, ...], start: int, count: int) -> Scored:
    import torch

    from service.vpr.datasets import load_traversal
    from service.vpr.metrics import GroundTruth
    from service.vpr.techniques import make_technique, technique_class

    root = shared_data("nordland")
    torch.set_num_threads(1)
    _, refs = load_traversal(root / "summer")
    _, queries = load_traversal(root / "winter")
    refs, queries = refs[start:start + count], queries[start:start + count]
    fitted = {t: make_technique(t, **({"seed": 0} if technique_class(t).seeded else {})).fit(refs)
              for t in techniques}
    sims = {t: np.asarray(tech.score_batch(queries), dtype=np.float32) for t, tech in fitted.items()}
    times: dict[str, list[float]] = {t: [] for t in techniques}
    for tech in fitted.values():
        tech.score(queries[0])  # warm-up
    for q in queries[:40]:
        for t, tech in fitted.items():
            t0 = time.perf_counter()
            tech.score(q)
            times[t].append(time.perf_counter() - t0)
    ms = {t: float(np.median(v) * 1e3) for t, v in times.items()}
    return Scored(sims, ms, GroundTruth.from_tolerance(count, count, TOLERANCE))


def validation_slice(techniques=("region_drosonet", "hog", "sad")) -> Scored:
    """The validation slice scored by ``techniques`` (cached for the test session)."""
    start, count = SLICE
    return _scored(tuple(techniques), start, count)
