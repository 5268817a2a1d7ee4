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
    for t in range(idx.shape[0]):
        _project_net(x[region[t]], idx[t], center[t], out[t])
    return out


@njit(**_OPTS)
def _project_net(xr, idx, center, out):
    """One net's F: out[j] = sum_k xr[idx[j, k]] - center[j] (exact integer sums)."""
    hidden, fan_in = idx.shape
    for j in range(hidden):
        acc = 0
        for k in range(fan_in):
            acc += np.int32(xr[idx[j, k]])
        out[j] = np.float32(acc) - center[j]


def _kth_largest_of(dtype):
    """``kth(keys, k)``: the k-th largest of ``dtype`` keys (k <= len), counting ties, i.e. the largest
    m with at least k keys >= m, by bisection on the value: exact, and about log2(max - min) counting
    passes that the compiler vectorises (comparisons in ``dtype``, so int16 keys fill 32 lanes)."""

    @njit(**_OPTS)
    def count_at_least(keys, m):
        c = 0
        for i in range(keys.shape[0]):
            c += 1 if keys[i] >= m else 0
        return c

    @njit(**_OPTS)
    def bisect(keys, k, lo, hi):
        while lo < hi:  # invariant: count(keys >= lo) >= k > count(keys >= hi + 1)
            mid = (lo + hi + 1) >> 1
            if count_at_least(keys, dtype(mid)) >= k:
                lo = mid
            else:
                hi = mid - 1
        return dtype(lo)

    @njit(**_OPTS)
    def kth(keys, k):
        lo = np.int64(keys[0])
        hi = lo
        for i in range(keys.shape[0]):
            v = np.int64(keys[i])
            lo = min(lo, v)
            hi = max(hi, v)
        return bisect(keys, k, lo, hi)

    @njit(**_OPTS)
    def kth_filtered(keys, k, scratch):
        """``kth`` for k much smaller than len(keys): bisect a strided sample of len/8 keys to a guess
        g that about 3k keys reach, copy out the keys >= g, and bisect those; when fewer than k keys
        reach g (unlikely), bisect all of them. Same result, fewer full passes. scratch: len(keys)."""
        n = keys.shape[0]
        step = 8
        m = n // step
        if k * 16 > n or m < 16:
            return kth(keys, k)
        sample = scratch[:m]
        for i in range(m):
            sample[i] = keys[i * step]
        g = kth(sample, min(m, 3 * k // step + 2))
        c = 0
        for i in range(n):  # branch-free compaction of the keys >= g into scratch[m:]
            scratch[m + c] = keys[i]
            c += 1 if keys[i] >= g else 0
            if m + c >= n:
                break
        if c < k or m + c >= n:
            return kth(keys, k)
        return kth(scratch[m:m + c], k)

    return kth, kth_filtered


_kth_largest_i16, _ = _kth_largest_of(np.int16)
_kth_largest_i32, _kth_largest_i32_filtered = _kth_largest_of(np.int32)


@njit(**_OPTS)
def _float_keys(f, keys):
    """int32 keys ordered as the float32 values ``f`` are (IEEE bits, negatives flipped; -0.0 = +0.0)."""
    bits = f.view(np.int32)
    for i in range(f.shape[0]):
        b = bits[i]
        b = 0 if b == np.int32(-2147483648) else b
        keys[i] = b ^ ((b >> 31) & np.int32(0x7FFFFFFF))
    return keys


@njit(**_OPTS)
def binarize(f, n_active, out):
    """O[t] = 1 where F[t] >= its n_active-th largest value, else 0 (ties keep every equal value)."""
    n_nets, hidden = f.shape
    keys = np.empty(hidden, dtype=np.int32)
    for t in range(n_nets):
        _float_keys(f[t], keys)
        thr = _kth_largest_i32(keys, n_active)
        for j in range(hidden):
            out[t, j] = 1 if keys[j] >= thr else 0
    return out


@njit(**_OPTS)
def binarize_products(g, offset, nets, center, n_active, out):
    """Batch codes from one slot's GEMM: F[q, t] = float32(g[q, i*h:(i+1)*h] + offset) - center[t] for
    t = nets[i], then :func:`binarize`'s threshold; writes out[q, t] (Q, T, h) int8."""
    n_queries = g.shape[0]
    hidden = out.shape[2]
    f = np.empty(hidden, dtype=np.float32)
    keys = np.empty(hidden, dtype=np.int32)
    for q in range(n_queries):
        for i in range(nets.shape[0]):
            t = nets[i]
            for j in range(hidden):
                f[j] = np.float32(g[q, i * hidden + j] + offset) - center[t, j]
            _float_keys(f, keys)
            thr = _kth_largest_i32(keys, n_active)
            for j in range(hidden):
                out[q, t, j] = 1 if keys[j] >= thr else 0
    return out


@njit(**_OPTS)
def int8_logits(o, wq, scale, out):
    """logits[t, n] = scale[t] * sum_{j: O[t,j]=1} Wq[t, j, n]  (the int8 layer W O, exact in int16)."""
    n_nets, hidden, n_places = wq.shape
    acc = np.empty(n_places, dtype=np.int16)
    act = np.empty(hidden, dtype=np.int64)
    for t in range(n_nets):
        c = 0
        for j in range(hidden):
            act[c] = j
            c += 1 if o[t, j] else 0
        _add_rows(wq[t], act, c, acc)
        s = scale[t]
        for n in range(n_places):
            out[t, n] = np.float32(acc[n]) * s
    return out


@njit(**_OPTS)
def topk_vote(probs, k, out):
    """Eq. 4.3-4.4: v = sum_t s^t restricted to s^t_n >= top_K(s^t); ``probs`` (T, N) float32 softmax
    rows (the float-weight path; int8 ensembles vote from their integer logits, below)."""
    n_nets, n_places = probs.shape
    k = min(k, n_places)
    keys = np.empty(n_places, dtype=np.int32)
    scratch = np.empty(n_places, dtype=np.int32)
    out[:] = 0.0
    for t in range(n_nets):
        p = probs[t]
        _float_keys(p, keys)
        thr = _kth_largest_i32_filtered(keys, k, scratch)
        for n in range(n_places):
            if keys[n] >= thr:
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


# -- RegionDrosoNet's int8 path: softmax and top-K vote from the exact integer logits ---------------
#
# Eq. 4.3-4.4 with int8 weights: net t's logits are l = scale[t] * a, a = Wq O an exact integer
# vector, so the top-K of the softmax s = softmax(l) is the top-K of ``a`` (s is increasing in a).
# The vote therefore selects on the integers (exact, ties kept) and adds s. The softmax uses our own
# exp (below) and fixed-order 16-lane sums, so one query's votes are bit-identical whether it is
# scored alone (:func:`region_votes`) or in a batch (:func:`int_topk_vote_batch`).

_LANES = 16
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)


@njit(**_OPTS)
def exp_below(logits, m, out):
    """out[n] = exp(logits[n] - m) for logits[n] <= m, float32: Cephes' expf polynomial (relative error
    < 2e-7; arguments below -87 are clamped there), written so the compiler vectorises it."""
    bits = out.view(np.int32)
    for i in range(logits.shape[0]):
        x = logits[i] - m
        x = x if x > np.float32(-87.0) else np.float32(-87.0)
        k = np.floor(x * _LOG2E + np.float32(0.5))
        r = x - k * _LN2_HI - k * _LN2_LO
        p = np.float32(1.9875691500e-4)
        p = p * r + np.float32(1.3981999507e-3)
        p = p * r + np.float32(8.3334519073e-3)
        p = p * r + np.float32(4.1665795894e-2)
        p = p * r + np.float32(1.6666665459e-1)
        p = p * r + np.float32(5.0000001201e-1)
        out[i] = p * r * r + r + np.float32(1.0)
        bits[i] += np.int32(k) << 23  # times 2**k
    return out


@njit(**_OPTS)
def _lane_sum(e):
    """sum(e) in float32 over 16 fixed lanes (lane l adds e[l], e[l + 16], ... in order), then the lanes
    in order, then the tail: the same result for any caller. The lanes are locals, so they stay in
    registers."""
    n = e.shape[0]
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
    s8 = s9 = s10 = s11 = s12 = s13 = s14 = s15 = np.float32(0.0)
    body = n - n % _LANES
    for i in range(0, body, _LANES):
        s0 += e[i]
        s1 += e[i + 1]
        s2 += e[i + 2]
        s3 += e[i + 3]
        s4 += e[i + 4]
        s5 += e[i + 5]
        s6 += e[i + 6]
        s7 += e[i + 7]
        s8 += e[i + 8]
        s9 += e[i + 9]
        s10 += e[i + 10]
        s11 += e[i + 11]
        s12 += e[i + 12]
        s13 += e[i + 13]
        s14 += e[i + 14]
        s15 += e[i + 15]
    s = np.float32(0.0)
    for v in (s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12, s13, s14, s15):
        s += v
    for i in range(body, n):
        s += e[i]
    return s


#: top-K candidates: places are split into this many groups (place i in group i % _GROUPS)
_GROUPS = 128


@njit(**_OPTS)
def _top_candidates(a, k, gmax, cand):
    """Write to ``cand`` the indices of a superset of a's top ``k`` (ties kept) and return its size.

    The k-th largest of the group maxima (group of i: i % _GROUPS) is a lower bound g of the k-th
    largest value, since k groups each hold a value >= g; so every top-k value is >= g and sits in a
    group whose maximum is >= g. Needs len(a) >= _GROUPS >= k. The group maxima are an element-wise
    max over rows of _GROUPS values (vectorised); only the groups that reach g are read again."""
    n = a.shape[0]
    rows = n // _GROUPS
    for g in range(_GROUPS):
        gmax[g] = a[g]
    for r in range(1, rows):
        row = a[r * _GROUPS:(r + 1) * _GROUPS]
        for g in range(_GROUPS):
            gmax[g] = max(gmax[g], row[g])
    for g in range(n - rows * _GROUPS):  # the last partial row
        gmax[g] = max(gmax[g], a[rows * _GROUPS + g])
    bound = _kth_largest_i16(gmax, k)
    c = 0
    for g in range(_GROUPS):
        if gmax[g] >= bound:
            for i in range(g, n, _GROUPS):  # branch-free compaction of the group's values >= bound
                cand[c] = i
                c += 1 if a[i] >= bound else 0
    return c


@njit(**_OPTS)
def _vote_row(a, scale, k, logits, e, gmax, cand, vals, out):
    """Add a net's top-K softmax values to ``out``: a (N,) int16 integer logits, scale their factor.
    gmax (_GROUPS,) int16, cand (N,) int32 and vals (N,) int16 are scratch."""
    n = a.shape[0]
    top = a[0]
    for i in range(n):
        top = max(top, a[i])
        logits[i] = np.float32(a[i]) * scale
    exp_below(logits, np.float32(top) * scale, e)
    z = _lane_sum(e)
    if 4 * k > _GROUPS or n < 2 * _GROUPS:  # small maps or large K: one pass over every place
        thr = _kth_largest_i16(a, k)
        for i in range(n):  # branch-free, so it vectorises: adding 0.0 leaves out[i] as it is
            out[i] += np.float64(e[i] / z) if a[i] >= thr else 0.0
        return
    c = _top_candidates(a, k, gmax, cand)
    for j in range(c):
        vals[j] = a[cand[j]]
    thr = _kth_largest_i16(vals[:c], k)
    for j in range(c):  # the same sums as the full pass: the other places would add 0.0
        i = cand[j]
        if a[i] >= thr:
            out[i] += np.float64(e[i] / z)


@njit(**_OPTS)
def _add_rows(w, act, c, acc):
    """acc[:] = sum of the int8 rows w[act[i]], i < c, in int16 (exact: |acc| <= c * 127 < 2**15 for
    c <= 258), eight rows per pass over acc."""
    n = w.shape[1]
    acc[:] = 0
    body = c - c % 8
    for i in range(0, body, 8):
        r0, r1, r2, r3 = w[act[i]], w[act[i + 1]], w[act[i + 2]], w[act[i + 3]]
        r4, r5, r6, r7 = w[act[i + 4]], w[act[i + 5]], w[act[i + 6]], w[act[i + 7]]
        for m in range(n):
            acc[m] += (((np.int16(r0[m]) + np.int16(r1[m])) + (np.int16(r2[m]) + np.int16(r3[m])))
                       + ((np.int16(r4[m]) + np.int16(r5[m])) + (np.int16(r6[m]) + np.int16(r7[m]))))
    for i in range(body, c):
        r0 = w[act[i]]
        for m in range(n):
            acc[m] += r0[m]


@njit(**_OPTS)
def _project_sums(xr, idx, sums):
    """One net's x H as exact integers: sums[j] = sum_k xr[idx[j, k]]."""
    hidden, fan_in = idx.shape
    for j in range(hidden):
        s = 0
        for k in range(fan_in):
            s += np.int32(xr[idx[j, k]])
        sums[j] = s


@njit(**_OPTS)
def _active_units(sums, center, centered, n_active, f, keys, act):
    """List in ``act`` the units j with F[j] = float32(sums[j]) - center[j] >= its n_active-th largest
    value (ties kept) and return how many. Uncentred (center 0) F is the integer sum itself, so the
    threshold is found on the integers (fewer bisection steps, the same units)."""
    hidden = sums.shape[0]
    if centered:
        for j in range(hidden):
            f[j] = np.float32(sums[j]) - center[j]
        _float_keys(f, keys)
    else:
        for j in range(hidden):
            keys[j] = sums[j]
    thr = _kth_largest_i32(keys, n_active)
    c = 0
    for j in range(hidden):
        act[c] = j
        c += 1 if keys[j] >= thr else 0
    return c


@njit(**_OPTS)
def vote_scratch(n_places):
    """The per-thread scratch of :func:`_vote_row`: logits, e, gmax, cand, vals."""
    return (np.empty(n_places, np.float32), np.empty(n_places, np.float32), np.empty(_GROUPS, np.int16),
            np.empty(n_places, np.int32), np.empty(n_places, np.int16))


#: the ``rule`` argument of the fused kernels: the softmax vote, or a rank vote (:func:`_rank_vote_row`)
SOFTMAX, BORDA, RECIPROCAL = 0, 1, 2


@njit(**_OPTS)
def region_votes(x, region, idx, center, centered, n_active, wq, scale, k, rule, offset, out):
    """One query, every stage fused per net (Fig. 3.1 and Eq. 4.3-4.4): F = xH - center, O = top
    n_active of F, a = Wq O (int16, exact), then the net's top-K vote into ``out`` (N,) float64: the
    softmax of scale * a (``rule`` SOFTMAX) or a rank vote (BORDA, RECIPROCAL with ``offset``), equal
    bit for bit to ``votes.rank_vote`` of the integer logits."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    n_places = wq.shape[2]
    k = min(k, n_places)
    sums = np.empty(hidden, dtype=np.int32)
    f = np.empty(hidden, dtype=np.float32)
    keys = np.empty(hidden, dtype=np.int32)
    act = np.empty(hidden, dtype=np.int64)
    acc = np.empty(n_places, dtype=np.int16)
    logits, e, gmax, cand, vals = vote_scratch(n_places)
    out[:] = 0.0
    for t in range(n_nets):
        _project_sums(x[region[t]], idx[t], sums)
        c = _active_units(sums, center[t], centered, n_active, f, keys, act)
        _add_rows(wq[t], act, c, acc)
        if rule == SOFTMAX:
            _vote_row(acc, scale[t], k, logits, e, gmax, cand, vals, out)
        else:
            _rank_vote_row(acc, k, rule == BORDA, offset, gmax, cand, vals, out)
    return out


@njit(**_OPTS)
def _rank_vote_row(a, k, borda, offset, gmax, cand, vals, out):
    """Add a net's rank vote (:mod:`service.vpr.votes`) to ``out``: a (N,) int16 exact logits, k <= N.
    A kept place (a >= the k-th largest value, ties kept) of rank r (kept places with a strictly larger
    value) adds (k - r) / k (``borda``) or 1 / (offset + r + 1) (reciprocal), in float64 as NumPy does.
    gmax (_GROUPS,) int16, cand (N,) int32 and vals (N,) int16 are scratch."""
    n = a.shape[0]
    if 4 * k > _GROUPS or n < 2 * _GROUPS:
        thr = _kth_largest_i16(a, k)
        c = 0
        for i in range(n):  # branch-free compaction of the kept places
            cand[c] = i
            c += 1 if a[i] >= thr else 0
    else:
        c0 = _top_candidates(a, k, gmax, cand)
        for j in range(c0):
            vals[j] = a[cand[j]]
        thr = _kth_largest_i16(vals[:c0], k)
        c = 0
        for j in range(c0):
            cand[c] = cand[j]
            c += 1 if vals[j] >= thr else 0
    for j in range(c):
        vals[j] = a[cand[j]]
    for j in range(c):
        v = vals[j]
        r = 0
        for i in range(c):
            r += 1 if vals[i] > v else 0
        if borda:
            w = np.float64(k - r) / np.float64(k)
        else:
            w = 1.0 / (offset + np.float64(r) + 1.0)
        out[cand[j]] += w


@njit(**_OPTS)
def int_votes_batch(a, scale, k, rule, offset, out):
    """:func:`region_votes`'s vote (``rule``, ``offset`` as there) for a batch: a (Q, T, N) int16 = Wq O
    per query and net."""
    n_queries, n_nets, n_places = a.shape
    k = min(k, n_places)
    logits, e, gmax, cand, vals = vote_scratch(n_places)
    for q in range(n_queries):
        out[q, :] = 0.0
        for t in range(n_nets):
            if rule == SOFTMAX:
                _vote_row(a[q, t], scale[t], k, logits, e, gmax, cand, vals, out[q])
            else:
                _rank_vote_row(a[q, t], k, rule == BORDA, offset, gmax, cand, vals, out[q])
    return out


@njit(**_OPTS)
def int_topk_vote_batch(a, scale, k, out):
    """:func:`int_votes_batch` with the softmax vote."""
    return int_votes_batch(a, scale, k, SOFTMAX, 0.0, out)


# -- pre-processing (ch. 4.1.2): exact integer area resizes ------------------------------------------


def area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, int]:
    """One axis of an area shrink from ``n_in`` to ``n_out`` <= n_in pixels, in integers.

    Output pixel o covers input [o * n_in / n_out, (o + 1) * n_in / n_out); input pixel i's weight is
    its overlap with that span, in units of 1 / n_out pixel, divided by g = gcd(n_in, n_out), so every
    output's weights sum to n_in / g. Returns ((n_out, taps) int64 input indices, (n_out, taps) int32
    weights, n_in / g); unused taps have weight 0 and a valid index.
    """
    if not 0 < n_out <= n_in:
        raise ValueError(f"an area shrink needs 0 < n_out <= n_in, got {n_in} -> {n_out}")
    g = int(np.gcd(n_in, n_out))
    taps = -(-n_in // n_out) + 1
    index = np.zeros((n_out, taps), np.int64)
    weights = np.zeros((n_out, taps), np.int32)
    for o in range(n_out):
        lo, hi = o * n_in, (o + 1) * n_in  # the span, in units of 1 / n_out input pixel
        for k in range(taps):
            i = min(lo // n_out + k, n_in - 1)
            index[o, k] = i
            if lo // n_out + k < n_in:
                weights[o, k] = max(0, min(hi, (i + 1) * n_out) - max(lo, i * n_out)) // g
    assert np.all(weights.sum(axis=1) == n_in // g)
    return index, weights, n_in // g


@njit(**_OPTS)
def area_shrink(gray, iy, wy, ix, wx, denominator, out):
    """out = the area-weighted mean of ``gray`` over each output pixel's footprint, rounded half to
    even: OpenCV's INTER_AREA shrink computed exactly in integers (a vertical pass vectorised along
    rows, then a horizontal one). Taps from :func:`area_taps`; ``denominator`` = product of the sums."""
    out_h, out_w = out.shape
    in_w = gray.shape[1]
    col = np.empty(in_w, dtype=np.int32)  # <= 255 * (n_in / g) per column: far from overflow
    sums = np.empty(out_w, dtype=np.int64)
    d = np.int64(denominator)
    inv_d = 1.0 / np.float64(denominator)
    for oy in range(out_h):
        col[:] = 0
        for k in range(wy.shape[1]):
            w = np.int32(wy[oy, k])
            row = gray[iy[oy, k]]
            for i in range(in_w):
                col[i] += w * np.int32(row[i])
        sums[:] = 0
        for k in range(wx.shape[1]):  # tap-major: each pass is a contiguous loop over the outputs
            for ox in range(out_w):
                sums[ox] += np.int64(wx[ox, k]) * col[ix[ox, k]]
        for ox in range(out_w):  # q = s // d via a float reciprocal, corrected to be exact
            s = sums[ox]
            q = np.int64(np.float64(s) * inv_d)
            r = s - q * d
            q += np.int64(r >= d) - np.int64(r < 0)
            r2 = 2 * (s - q * d)
            q += np.int64(r2 > d) | (np.int64(r2 == d) & (q & 1))  # half to even, branch-free
            out[oy, ox] = q
    return out


@njit(**_OPTS)
def region_cells(mosaic, grids, cell_h, cell_w, out):
    """out[p] = region p (row-major cells of each (rows, cols) grid, grids in order) of a 4x4 mosaic of
    cell_h x cell_w cells, box-averaged to one cell and rounded half to even (Eq. 4.1, 4.5)."""
    mh, mw = mosaic.shape
    vert = np.empty(mw, dtype=np.int32)
    small = np.empty(mw, dtype=np.int32)
    p0 = 0
    for gi in range(grids.shape[0]):
        rows, cols = grids[gi, 0], grids[gi, 1]
        fy, fx = 4 // rows, 4 // cols
        shift = 0
        while (1 << shift) < fy * fx:
            shift += 1
        half = np.int32((1 << shift) >> 1)
        mask = np.int32((1 << shift) - 1)
        gw = mw // fx
        for yy in range(mh // fy):  # one row of the grid's downscaled image, rows * cell_h in all
            vert[:] = 0
            for dy in range(fy):
                src = mosaic[yy * fy + dy]
                for i in range(mw):
                    vert[i] += np.int32(src[i])
            if fx == 1:
                small[:gw] = vert[:gw]
            elif fx == 2:
                for x in range(gw):
                    small[x] = vert[2 * x] + vert[2 * x + 1]
            else:
                for x in range(gw):
                    small[x] = vert[4 * x] + vert[4 * x + 1] + vert[4 * x + 2] + vert[4 * x + 3]
            if shift:  # rounded half to even, branch-free (shift 0: one pixel, nothing to round)
                for x in range(gw):
                    t = small[x]
                    q = t >> shift
                    rem = t & mask
                    small[x] = q + (np.int32(rem > half) | (np.int32(rem == half) & (q & 1)))
            r, y = yy // cell_h, yy % cell_h
            for c in range(cols):
                dst = out[p0 + r * cols + c]
                for xc in range(cell_w):
                    dst[y * cell_w + xc] = small[c * cell_w + xc]
        p0 += rows * cols
    return out
