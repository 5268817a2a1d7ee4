"""Compiled (numba) rank votes of a DrosoNet ensemble (:mod:`service.vpr.votes`: Borda and reciprocal
rank over each net's top K), fused per net like the softmax vote of :mod:`service.vpr._kernels`.

Thesis ch. 4, Eq. 4.3-4.4 keep each net's top K places and sum a vote over the nets; the rank rules
replace the softmax value of a kept place by a function of its rank r (the number of the net's places
with a strictly larger logit): ``(K - r) / K`` (Borda) or ``1 / (offset + r + 1)`` (reciprocal rank).
Per net: the K-th largest integer logit by bisection (:func:`service.vpr._kernels._kth_largest_i16`,
exact), the places that reach it (ties kept) compacted, their values sorted once, each rank read by a
binary search. The integer logits are exact, so the votes equal :func:`service.vpr.votes.rank_vote`'s
(the nets are added in the same order, in float64).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._kernels import _OPTS, _active_units, _add_rows, _kth_largest_i16, _project_sums


@njit(**_OPTS)
def _rank_row(a, k, borda, offset, cand, vals, srt, out):
    """Add one net's rank vote to ``out`` (N,) float64: a (N,) int16 logits; cand (N,) int32, vals and
    srt (N,) int16 scratch."""
    n = a.shape[0]
    thr = _kth_largest_i16(a, k)
    c = 0
    for i in range(n):  # branch-free compaction of the places that reach the K-th value
        cand[c] = i
        c += 1 if a[i] >= thr else 0
    for j in range(c):
        vals[j] = a[cand[j]]
        srt[j] = vals[j]
    s = np.sort(srt[:c])  # ascending
    for j in range(c):
        r = c - np.searchsorted(s, vals[j], side="right")  # kept values strictly larger
        if borda:
            out[cand[j]] += (k - r) / np.float64(k)
        else:
            out[cand[j]] += 1.0 / (offset + r + 1.0)


@njit(**_OPTS)
def region_rank_votes(x, region, idx, center, centered, n_active, wq, k, borda, offset, out):
    """One query, every stage fused per net (Fig. 3.1): F = xH - center, O = top n_active of F,
    a = Wq O (int16, exact), then the net's rank vote into ``out`` (N,) float64."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    n_places = wq.shape[2]
    k = min(k, n_places)
    sums = np.empty(hidden, dtype=np.int32)
    f = np.empty(hidden, dtype=np.float32)
    keys = np.empty(hidden, dtype=np.int32)
    act = np.empty(hidden, dtype=np.int64)
    acc = np.empty(n_places, dtype=np.int16)
    cand = np.empty(n_places, dtype=np.int32)
    vals = np.empty(n_places, dtype=np.int16)
    srt = np.empty(n_places, dtype=np.int16)
    out[:] = 0.0
    for t in range(n_nets):
        _project_sums(x[region[t]], idx[t], sums)
        c = _active_units(sums, center[t], centered, n_active, f, keys, act)
        _add_rows(wq[t], act, c, acc)
        _rank_row(acc, k, borda, offset, cand, vals, srt, out)
    return out


@njit(**_OPTS)
def int_rank_vote_batch(a, k, borda, offset, out):
    """The rank vote of a batch of integer logits a (Q, T, N) int16 into ``out`` (Q, N) float64."""
    n_queries, n_nets, n_places = a.shape
    k = min(k, n_places)
    cand = np.empty(n_places, dtype=np.int32)
    vals = np.empty(n_places, dtype=np.int16)
    srt = np.empty(n_places, dtype=np.int16)
    for q in range(n_queries):
        out[q, :] = 0.0
        for t in range(n_nets):
            _rank_row(a[q, t], k, borda, offset, cand, vals, srt, out[q])
    return out
