"""How an ensemble's nets vote (thesis ch. 4, Eq. 4.3-4.4, and rank votes chosen on the tuning block).

Each net t of a RegionDrosoNet gives a logit vector ``a_t`` over the N places. A vote turns the T
vectors into one similarity vector ``v`` (higher = more similar). Every rule keeps, per net, only its
top K places (ties at the K-th value kept, as Eq. 4.3 does with ``>=``):

- ``softmax`` (the thesis, Eq. 4.3-4.4): ``v_n = sum_t softmax(a_t / T)_n`` over the kept places;
  ``T`` (``temperature``) is 1 in the thesis.
- ``borda``: a kept place of rank ``r`` (the number of places with a strictly larger logit, 0 for
  the best) adds ``(K - r) / K``: the net's scale and the shape of its softmax no longer matter,
  only the order of its K best places.
- ``reciprocal``: reciprocal rank fusion, a kept place adds ``1 / (offset + r + 1)``.

The rank rules read only the order of each net's logits, so they are computed on the exact int16
logits ``Wq O`` of the int8 nets (:mod:`service.vpr.drosonet`), on every kernel path alike. The
default rule is chosen on the Nordland tuning block by ``benchmarks/tuning/vote.py`` (its JSON
holds the grid and the winner); the thesis's rule stays available as ``rule="softmax"``,
``temperature=1`` (``preset="thesis"``).
"""
from __future__ import annotations

import numpy as np

RULES = ("softmax", "borda", "reciprocal")


def check(rule: str, k: int, temperature: float = 1.0, offset: float = 0.0) -> None:
    """One-line errors for a bad vote configuration."""
    if rule not in RULES:
        raise ValueError(f"vote must be one of {', '.join(RULES)}, got {rule!r}")
    if int(k) < 1:
        raise ValueError(f"top_k must be >= 1, got {k}")
    if not (0 < float(temperature) < float("inf")):
        raise ValueError(f"vote_temperature must be a positive number, got {temperature}")
    if not (0 <= float(offset) < float("inf")):
        raise ValueError(f"vote_offset must be a number >= 0, got {offset}")


def ranks_of_top(a: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """For rows ``a`` (R, N): a mask of each row's top ``k`` places (ties at the k-th value kept)
    and, where the mask is set, the place's rank (places with a strictly larger value)."""
    a = np.asarray(a)
    r, n = a.shape
    k = min(int(k), n)
    top = np.sort(np.partition(a, n - k, axis=1)[:, n - k:], axis=1)[:, ::-1]  # (R, k) descending
    kept = a >= top[:, -1:]
    rank = np.zeros(a.shape, dtype=np.int64)
    rows, cols = np.nonzero(kept)
    # rank of value x in a row = number of the row's top-k values > x (every larger value is kept)
    if np.issubdtype(a.dtype, np.integer) and a.dtype.itemsize <= 2:
        # one global searchsorted: row i's descending top values become keys i * 2**17 + (2**16 - v),
        # increasing over the whole flattened array
        base = (np.arange(r, dtype=np.int64) << 17)[:, None]
        flat = (base + (1 << 16) - top.astype(np.int64)).ravel()
        keys = (rows.astype(np.int64) << 17) + (1 << 16) - a[rows, cols].astype(np.int64)
        rank_vals = np.searchsorted(flat, keys, side="left") - rows * k
    else:
        neg = -top
        vals = -a[rows, cols]
        rank_vals = np.empty(rows.shape[0], dtype=np.int64)
        for i in range(r):  # searchsorted per row (rows are short: top k values)
            lo, hi = np.searchsorted(rows, [i, i + 1])
            rank_vals[lo:hi] = np.searchsorted(neg[i], vals[lo:hi], side="left")
    rank[rows, cols] = rank_vals
    return kept, rank


def rank_weights(rank: np.ndarray, kept: np.ndarray, rule: str, k: int, offset: float = 0.0) -> np.ndarray:
    """The vote of each kept place of rank ``rank`` under a rank rule (0 elsewhere), float64."""
    if rule == "borda":
        w = (int(k) - rank) / float(k)
    elif rule == "reciprocal":
        w = 1.0 / (float(offset) + rank + 1.0)
    else:
        raise ValueError(f"{rule!r} is not a rank rule")
    return np.where(kept, w, 0.0)


def rank_vote(a: np.ndarray, rule: str, k: int, offset: float = 0.0) -> np.ndarray:
    """(..., N) float64 rank vote of logits ``a`` (..., T, N) (one query (T, N) or a batch)."""
    a = np.asarray(a)
    lead, (t, n) = a.shape[:-2], a.shape[-2:]
    rows = a.reshape(-1, n)
    kept, rank = ranks_of_top(rows, k)
    w = rank_weights(rank, kept, rule, min(int(k), n), offset)
    return w.reshape(*lead, t, n).sum(axis=-2)


def softmax_vote(a: np.ndarray, scale: np.ndarray, k: int, temperature: float = 1.0) -> np.ndarray:
    """Eq. 4.3-4.4 in NumPy on integer logits ``a`` (..., T, N) with per-net ``scale`` (T,): the sum
    over nets of ``softmax(scale_t a_t / T)`` on each net's top K. A reference for the fused kernels
    (float64 here, float32 there: the same ranking up to rounding)."""
    a = np.asarray(a)
    n = a.shape[-1]
    x = a.astype(np.float64) * (np.asarray(scale, np.float64)[:, None] / float(temperature))
    x -= x.max(axis=-1, keepdims=True)
    e = np.exp(x)
    p = e / e.sum(axis=-1, keepdims=True)
    rows = a.reshape(-1, n)
    kk = min(int(k), n)
    thr = np.partition(rows, n - kk, axis=1)[:, n - kk].reshape(*a.shape[:-1], 1)
    return np.where(a >= thr, p, 0.0).sum(axis=-2)
