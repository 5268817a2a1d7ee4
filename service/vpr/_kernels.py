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


_kth_largest_i16, _kth_largest_i16_filtered = _kth_largest_of(np.int16)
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
    """sum(e) in float32 over 16 fixed lanes, then in order: the same result for any caller."""
    n = e.shape[0]
    acc = np.zeros(_LANES, dtype=np.float32)
    body = n - n % _LANES
    for i0 in range(0, body, _LANES):
        for j in range(_LANES):
            acc[j] += e[i0 + j]
    s = np.float32(0.0)
    for j in range(_LANES):
        s += acc[j]
    for i in range(body, n):
        s += e[i]
    return s


@njit(**_OPTS)
def _vote_row(a, scale, k, logits, e, scratch, out):
    """Add a net's top-K softmax values to ``out``: a (N,) int16 integer logits, scale their factor."""
    n = a.shape[0]
    top = a[0]
    for i in range(n):
        top = max(top, a[i])
        logits[i] = np.float32(a[i]) * scale
    exp_below(logits, np.float32(top) * scale, e)
    z = _lane_sum(e)
    thr = _kth_largest_i16_filtered(a, k, scratch)
    for i in range(n):  # branch-free, so it vectorises: adding 0.0 leaves out[i] as it is
        out[i] += np.float64(e[i] / z) if a[i] >= thr else 0.0


@njit(**_OPTS)
def region_votes(x, region, idx, center, n_active, wq, scale, k, out):
    """One query, every stage fused per net (Fig. 3.1 and Eq. 4.3-4.4): F = xH - center, O = top
    n_active of F, a = Wq O (int16, exact), then the net's top-K softmax vote into ``out`` (N,) float64."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    n_places = wq.shape[2]
    k = min(k, n_places)
    f = np.empty(hidden, dtype=np.float32)
    keys = np.empty(hidden, dtype=np.int32)
    acc = np.empty(n_places, dtype=np.int16)  # |sum| <= hidden * 127 < 2**15 (hidden <= 258)
    logits = np.empty(n_places, dtype=np.float32)
    e = np.empty(n_places, dtype=np.float32)
    scratch = np.empty(n_places, dtype=np.int16)
    out[:] = 0.0
    for t in range(n_nets):
        _project_net(x[region[t]], idx[t], center[t], f)
        _float_keys(f, keys)
        thr = _kth_largest_i32(keys, n_active)
        acc[:] = 0
        for j in range(hidden):
            if keys[j] >= thr:
                row = wq[t, j]
                for n in range(n_places):
                    acc[n] += row[n]
        _vote_row(acc, scale[t], k, logits, e, scratch, out)
    return out


@njit(**_OPTS)
def int_topk_vote_batch(a, scale, k, out):
    """:func:`region_votes`'s vote for a batch: a (Q, T, N) int16 = Wq O per query and net."""
    n_queries, n_nets, n_places = a.shape
    k = min(k, n_places)
    logits = np.empty(n_places, dtype=np.float32)
    e = np.empty(n_places, dtype=np.float32)
    scratch = np.empty(n_places, dtype=np.int16)
    for q in range(n_queries):
        out[q, :] = 0.0
        for t in range(n_nets):
            _vote_row(a[q, t], scale[t], k, logits, e, scratch, out[q])
    return out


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
