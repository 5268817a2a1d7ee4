"""A similarity vector reduced to its best places: what SIC reads of a frame (thesis ch. 5.1.1, Eq. 5.1-5.3).

SIC (Eq. 5.1) reads, of each stored frame, the maxima of a few windows of 2W+1 places along the
trajectories of the current frame's K best places, each z-scored with its own vector's mean and std
(Eq. 5.3). Those reads fall near the best places of that frame when the trajectory is right; so a
frame can be kept as its M best places (ids and values), its mean and std over all N places, and a
*floor*: a value no place outside the M is above. A window that holds a kept place then has its
exact maximum (every other place in it is at most the floor, and every kept value at least the
floor); a window with no kept place is filled (``sequence/sic.py``, ``FILL``): by default with the
expected maximum of its places drawn from the places not kept, whose mean and std follow from the
vector's moments and the kept values, never above the floor. Storage and per-frame work are then
O(M) instead of O(N): the thesis's own argument for SIC's cost being independent of N (ch. 5.2.2,
Fig. 5.5), carried over to the memory and the per-frame intake.

Made by :meth:`Candidates.from_vector` (an exact reduction: floor = the M-th best value) or by a
technique that never computes all N values (an approximate index: its M results, the mean and std
estimated, the floor the worst of the M).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def moments(v):
    """Mean and population std (two passes, float64) of a finite vector, the statistics of Eq. 5.3;
    fastmath lets both reductions vectorise (the inputs are finite, checked before). SIC's whole-vector
    path uses the same function, so a reduction keeps the exact statistics SIC would compute."""
    n = v.shape[0]
    s = 0.0
    for i in range(n):
        s += v[i]
    m = s / n
    q = 0.0
    for i in range(n):
        d = v[i] - m
        q += d * d
    return m, math.sqrt(q / n)


@dataclass(frozen=True)
class Candidates:
    """The ``M`` best places of one technique's similarity vector over ``n_places`` places.

    ``ids``: int64, strictly increasing, in ``[0, n_places)``; ``values``: their similarities
    (float32, higher = more similar); ``mean`` and ``std``: of the whole vector (Eq. 5.3; std 0 for
    a constant vector); ``floor``: no place outside ``ids`` is more similar than this (at most the
    smallest of ``values``).
    """

    ids: np.ndarray
    values: np.ndarray
    n_places: int
    mean: float
    std: float
    floor: float

    @classmethod
    def from_vector(cls, vector: Any, m: int) -> "Candidates":
        """The exact reduction of a finite vector to its ``m`` best places (all of them when
        ``m >= N``). O(N): one partition and the two moments."""
        v = np.asarray(vector)
        if v.ndim != 1 or v.size < 1:
            raise ValueError(f"expected a non-empty 1-d similarity vector, got shape {v.shape}")
        if m < 1:
            raise ValueError(f"keep at least one candidate, got m={m}")
        if v.dtype != np.float32 and v.dtype != np.float64:
            v = v.astype(np.float64)
        v = np.ascontiguousarray(v)
        n = v.size
        if m >= n:
            ids = np.arange(n, dtype=np.int64)
        else:
            ids = np.sort(np.argpartition(v, n - m)[n - m:]).astype(np.int64)
        values = np.ascontiguousarray(v[ids], dtype=np.float32)  # SIC stores float32, as for whole vectors
        mean, std = moments(v)
        return cls(ids, values, n, float(mean), float(std), float(values.min()))

    @property
    def size(self) -> int:
        return int(self.ids.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.ids.nbytes + self.values.nbytes) + 4 * 8

    def dense(self) -> np.ndarray:
        """The float32 vector with the kept values and the floor everywhere else (equal to the
        original vector when every place is kept)."""
        out = np.full(self.n_places, np.float32(self.floor), dtype=np.float32)
        out[self.ids] = self.values
        return out


def check_candidates(name: str, value: Candidates, n_places: int) -> tuple[Candidates | None, str | None]:
    """Check one technique's candidates for one frame, as ``clean_vector`` checks a vector:
    ``(candidates, None)`` when usable, ``(None, reason)`` when the technique counts as failed."""
    if value.n_places != n_places:
        return None, f"{name} failed: candidates over {value.n_places} places, the map has {n_places}"
    try:
        ids = np.asarray(value.ids)
        vals = np.asarray(value.values)
    except (TypeError, ValueError) as exc:
        return None, f"{name} failed: candidates are not numeric ({exc})"
    if ids.ndim != 1 or vals.shape != ids.shape or ids.size < 1:
        return None, f"{name} failed: candidates need one value per id (ids {ids.shape}, values {vals.shape})"
    if not np.issubdtype(ids.dtype, np.integer) or not np.issubdtype(vals.dtype, np.number):
        return None, f"{name} failed: candidate ids must be integers and values numbers"
    if ids[0] < 0 or ids[-1] >= n_places or (ids.size > 1 and not bool(np.all(ids[1:] > ids[:-1]))):
        return None, f"{name} failed: candidate ids must be strictly increasing places in [0, {n_places})"
    vals = vals.astype(np.float32, copy=False)
    scalars = (value.mean, value.std, value.floor)
    if not np.isfinite(vals).all() or not all(math.isfinite(float(x)) for x in scalars):
        return None, f"{name} failed: non-finite candidate values or statistics"
    if value.std < 0:
        return None, f"{name} failed: negative std {value.std}"
    floor = float(np.float32(value.floor))
    if floor > float(vals.min()):
        return None, f"{name} failed: floor {value.floor} is above a kept value"
    if ids.dtype != np.int64 or not ids.flags.c_contiguous or vals is not value.values or floor != value.floor:
        value = Candidates(np.ascontiguousarray(ids, dtype=np.int64), np.ascontiguousarray(vals), n_places,
                           float(value.mean), float(value.std), floor)
    return value, None
