"""Compiled (numba) inner loops of the DrosoNet ensemble: one pass over all nets, no Python loop.

These are the hot paths of a single-query match (thesis ch. 3.1.1 and 4.2); :mod:`service.vpr.drosonet`
documents the maths. All integer arithmetic is exact, so these kernels and the batched torch path give
bit-identical codes and logits.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(cache=True, nogil=True, fastmath=False, boundscheck=False)


@njit(**_OPTS)
def project(x, region, idx, center, out):
    """F[t, j] = sum_k x[region[t], idx[t, j, k]] - center[t, j]   (F = x H - H^T mu, Fig. 3.1).

    x: (P, D) uint8 region inputs; region: (T,) int; idx: (T, h, f) uint16 row indices of the ones
    in each column of H; center: (T, h) float32; out: (T, h) float32.
    """
    n_nets, hidden, fan_in = idx.shape
    for t in range(n_nets):
        xr = x[region[t]]
        for j in range(hidden):
            acc = 0
            for k in range(fan_in):
                acc += np.int32(xr[idx[t, j, k]])
            out[t, j] = np.float32(acc) - center[t, j]
    return out


@njit(**_OPTS)
def _select_kth_largest(values, k):
    """The k-th largest entry of a scratch array (reordered in place): Hoare quickselect, O(n)."""
    lo, hi = 0, values.shape[0] - 1
    target = values.shape[0] - k  # index of the k-th largest in ascending order
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break
    return values[target]


@njit(**_OPTS)
def binarize(f, n_active, out):
    """O[t] = 1 where F[t] >= its n_active-th largest value, else 0 (ties keep every equal value)."""
    n_nets, hidden = f.shape
    tmp = np.empty(hidden, dtype=f.dtype)
    for t in range(n_nets):
        tmp[:] = f[t]
        thr = _select_kth_largest(tmp, n_active)
        for j in range(hidden):
            out[t, j] = 1 if f[t, j] >= thr else 0
    return out


@njit(**_OPTS)
def int8_logits(o, wq, scale, out):
    """logits[t, n] = scale[t] * sum_{j: O[t,j]=1} Wq[t, j, n]  (the int8 layer W O, exact in int32)."""
    n_nets, hidden, n_places = wq.shape
    acc = np.empty(n_places, dtype=np.int16)  # |sum| <= hidden * 127 = 24384 < 2**15 for hidden <= 258
    for t in range(n_nets):
        acc[:] = 0
        for j in range(hidden):
            if o[t, j]:
                row = wq[t, j]
                for n in range(n_places):
                    acc[n] += row[n]
        s = scale[t]
        for n in range(n_places):
            out[t, n] = np.float32(acc[n]) * s
    return out


@njit(**_OPTS)
def _kth_largest(values, k, heap):
    """The k-th largest value of ``values`` via a size-k min-heap (O(N log k), no full sort)."""
    for i in range(k):
        heap[i] = values[i]
    # heapify
    for start in range(k // 2 - 1, -1, -1):
        _sift(heap, start, k)
    for i in range(k, values.shape[0]):
        v = values[i]
        if v > heap[0]:
            heap[0] = v
            _sift(heap, 0, k)
    return heap[0]


@njit(**_OPTS)
def _sift(heap, i, k):
    while True:
        left = 2 * i + 1
        if left >= k:
            return
        child = left
        if left + 1 < k and heap[left + 1] < heap[left]:
            child = left + 1
        if heap[child] < heap[i]:
            heap[i], heap[child] = heap[child], heap[i]
            i = child
        else:
            return


@njit(**_OPTS)
def topk_vote(probs, k, out):
    """Eq. 4.3-4.4: v = sum_t s^t restricted to s^t_n >= top_K(s^t); ``probs`` (T, N) = softmax rows."""
    n_nets, n_places = probs.shape
    k = min(k, n_places)
    heap = np.empty(k, dtype=probs.dtype)
    out[:] = 0.0
    for t in range(n_nets):
        p = probs[t]
        thr = _kth_largest(p, k, heap)
        for n in range(n_places):
            if p[n] >= thr:
                out[n] += p[n]
    return out


@njit(**_OPTS)
def window_vote(probs, r, out):
    """Eq. 3.1-3.5: v = sum_d s^d kept only within [p^d - r, p^d + r], p^d = argmax s^d."""
    n_nets, n_places = probs.shape
    out[:] = 0.0
    for d in range(n_nets):
        p = probs[d]
        best = 0
        for n in range(n_places):
            if p[n] > p[best]:
                best = n
        lo = max(0, best - r)
        hi = min(n_places - 1, best + r)
        for n in range(lo, hi + 1):
            out[n] += p[n]
    return out


@njit(**_OPTS)
def topk_vote_batch(probs, k, out):
    """topk_vote for every query of a (Q, T, N) batch (callers parallelise over chunks of queries)."""
    for q in range(probs.shape[0]):
        topk_vote(probs[q], k, out[q])
    return out


@njit(**_OPTS)
def window_vote_batch(probs, r, out):
    for q in range(probs.shape[0]):
        window_vote(probs[q], r, out[q])
    return out


@njit(**_OPTS)
def float_logits(o, w, out):
    """logits[t, n] = sum_{j: O[t,j]=1} W[t, j, n] for float weights, summed in a fixed order."""
    n_nets, hidden, n_places = w.shape
    for t in range(n_nets):
        out[t, :] = 0.0
        for j in range(hidden):
            if o[t, j]:
                row = w[t, j]
                for n in range(n_places):
                    out[t, n] += row[n]
    return out
