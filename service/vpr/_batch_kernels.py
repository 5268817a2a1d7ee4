"""Compiled (numba) batch kernels of the DrosoNet ensemble: many queries per pass over each net.

Thesis ch. 3.1.1 (Fig. 3.1: F = x H, O = top 50% of F, W O) and ch. 4.2 (Eq. 4.3-4.4, top-K vote).
:mod:`service.vpr.drosonet` documents the maths; :mod:`service.vpr._kernels` holds the single-query
kernels, whose per-net steps (active units, int8 row sums, the vote) these call, so a query's codes,
integer logits and votes are bit-identical whether it is scored alone or in a batch.

The projection x H gathers ``fan_in`` pixels per hidden unit. For one query that is one byte load per
pixel; here 16 queries share each load: the inputs are laid out lane-major, (P, blocks, 2048, 16)
bytes, read as two uint64 words per pixel, and each word's even and odd bytes are summed in 16-bit
lanes of two uint64 accumulators (SWAR: the sums stay below fan_in * 255 < 2**16, so no lane carries
into the next). Everything is integer arithmetic, hence exact and independent of the order.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._kernels import (BORDA, SOFTMAX, _OPTS, _active_units, _add_rows, _rank_vote_row, _vote_row, exp_below,
                       vote_scratch)

LANES = 16  # queries per block: two uint64 words of input bytes per pixel
_EVEN = np.uint64(0x00FF00FF00FF00FF)
_EIGHT = np.uint64(8)
_LANE_MASK = np.uint64(0xFFFF)


def lane_blocks(x: np.ndarray) -> np.ndarray:
    """(Q, P, D) uint8 inputs -> (P, ceil(Q / 16), D, 2) uint64, the lane-major layout of the kernels
    (query q is lane q % 16 of block q // 16; missing queries of the last block are zeros)."""
    n_queries, n_slots, dim = x.shape
    if dim % 8:
        raise ValueError(f"inputs must have a multiple of 8 values, got {dim}")
    blocks = -(-n_queries // LANES)
    padded = x
    if n_queries % LANES:
        padded = np.zeros((blocks * LANES, n_slots, dim), np.uint8)
        padded[:n_queries] = x
    out = np.empty((n_slots, blocks, dim, 2), np.uint64)
    _to_lanes(np.ascontiguousarray(padded).view(np.uint64), out)
    return out


_M32 = np.uint64(0x00000000FFFFFFFF)
_M16 = np.uint64(0x0000FFFF0000FFFF)
_M8 = np.uint64(0x00FF00FF00FF00FF)


@njit(**_OPTS)
def _swap(a, b, mask, shift):
    """One stage of an 8 x 8 byte transpose: the ``mask`` parts of b move up into a, a's others down."""
    return (a & mask) | ((b << shift) & ~mask), ((a >> shift) & mask) | (b & ~mask)


@njit(**_OPTS)
def _to_lanes(x, out):
    """x (Q, P, D/8) uint64 (Q a multiple of 16) -> out (P, Q/16, D, 2): word h of out[p, b, d] holds
    pixel d of queries 16b + 8h .. 16b + 8h + 7, one per byte. 8 x 8 byte blocks are transposed in
    registers (three stages of swaps), so every load and store is a whole word."""
    n_slots, words = x.shape[1], x.shape[2]
    for b in range(out.shape[1]):
        for half in range(2):
            q0 = 16 * b + 8 * half
            for p in range(n_slots):
                dst = out[p, b]
                for wd in range(words):
                    w0, w4 = _swap(x[q0, p, wd], x[q0 + 4, p, wd], _M32, np.uint64(32))
                    w1, w5 = _swap(x[q0 + 1, p, wd], x[q0 + 5, p, wd], _M32, np.uint64(32))
                    w2, w6 = _swap(x[q0 + 2, p, wd], x[q0 + 6, p, wd], _M32, np.uint64(32))
                    w3, w7 = _swap(x[q0 + 3, p, wd], x[q0 + 7, p, wd], _M32, np.uint64(32))
                    w0, w2 = _swap(w0, w2, _M16, np.uint64(16))
                    w1, w3 = _swap(w1, w3, _M16, np.uint64(16))
                    w4, w6 = _swap(w4, w6, _M16, np.uint64(16))
                    w5, w7 = _swap(w5, w7, _M16, np.uint64(16))
                    w0, w1 = _swap(w0, w1, _M8, np.uint64(8))
                    w2, w3 = _swap(w2, w3, _M8, np.uint64(8))
                    w4, w5 = _swap(w4, w5, _M8, np.uint64(8))
                    w6, w7 = _swap(w6, w7, _M8, np.uint64(8))
                    d = 8 * wd
                    dst[d, half] = w0
                    dst[d + 1, half] = w1
                    dst[d + 2, half] = w2
                    dst[d + 3, half] = w3
                    dst[d + 4, half] = w4
                    dst[d + 5, half] = w5
                    dst[d + 6, half] = w6
                    dst[d + 7, half] = w7


@njit(**_OPTS)
def _project_block(xw, idx, acc):
    """x H of one net for a block of 16 queries: acc[j, 2w + o] holds, in its four 16-bit lanes, the sums
    of the even (o = 0) or odd (o = 1) input bytes of word w, i.e. of queries 8w + 2m + o, m = 0..3."""
    hidden, fan_in = idx.shape
    for j in range(hidden):
        e0 = np.uint64(0)
        o0 = np.uint64(0)
        e1 = np.uint64(0)
        o1 = np.uint64(0)
        for k in range(fan_in):
            i = idx[j, k]
            w0 = xw[i, 0]
            w1 = xw[i, 1]
            e0 += w0 & _EVEN
            o0 += (w0 >> _EIGHT) & _EVEN
            e1 += w1 & _EVEN
            o1 += (w1 >> _EIGHT) & _EVEN
        acc[j, 0] = e0
        acc[j, 1] = o0
        acc[j, 2] = e1
        acc[j, 3] = o1


@njit(**_OPTS)
def _lane_sums(acc, lane, sums):
    """sums[j] = the x H sum of query ``lane`` of a block, from :func:`_project_block`'s accumulators."""
    word = 2 * (lane // 8) + lane % 2
    shift = np.uint64(16 * ((lane % 8) // 2))
    for j in range(sums.shape[0]):
        sums[j] = np.int32((acc[j, word] >> shift) & _LANE_MASK)


@njit(**_OPTS)
def votes(xw, n_queries, region, idx, center, centered, n_active, wq, scale, k, rule, offset, out):
    """:func:`service.vpr._kernels.region_votes` of every query of a batch: xw from :func:`lane_blocks`,
    out (Q, N) float64. Net by net, so each net's int8 W is read from memory once per batch."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    n_places = wq.shape[2]
    k = min(k, n_places)
    acc = np.empty((hidden, 4), np.uint64)
    sums = np.empty(hidden, np.int32)
    f = np.empty(hidden, np.float32)
    keys = np.empty(hidden, np.int32)
    act = np.empty(hidden, np.int64)
    a = np.empty(n_places, np.int16)
    logits, e, gmax, cand, vals = vote_scratch(n_places)
    out[:] = 0.0
    for t in range(n_nets):
        for b in range(xw.shape[1]):
            _project_block(xw[region[t], b], idx[t], acc)
            for lane in range(min(LANES, n_queries - b * LANES)):
                _lane_sums(acc, lane, sums)
                c = _active_units(sums, center[t], centered, n_active, f, keys, act)
                _add_rows(wq[t], act, c, a)
                if rule == SOFTMAX:
                    _vote_row(a, scale[t], k, logits, e, gmax, cand, vals, out[b * LANES + lane])
                else:
                    _rank_vote_row(a, k, rule == BORDA, offset, gmax, cand, vals, out[b * LANES + lane])
    return out


@njit(**_OPTS)
def int_logits(xw, n_queries, region, idx, center, centered, n_active, wq, out):
    """out[q, t] = Wq O of query q and net t, (Q, T, N) int16, exact: :func:`votes` without the vote."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    acc = np.empty((hidden, 4), np.uint64)
    sums = np.empty(hidden, np.int32)
    f = np.empty(hidden, np.float32)
    keys = np.empty(hidden, np.int32)
    act = np.empty(hidden, np.int64)
    for t in range(n_nets):
        for b in range(xw.shape[1]):
            _project_block(xw[region[t], b], idx[t], acc)
            for lane in range(min(LANES, n_queries - b * LANES)):
                _lane_sums(acc, lane, sums)
                c = _active_units(sums, center[t], centered, n_active, f, keys, act)
                _add_rows(wq[t], act, c, out[b * LANES + lane, t])
    return out


@njit(**_OPTS)
def codes(xw, n_queries, region, idx, center, centered, n_active, nets, out):
    """out[q, i] = the binary code O (int8 0/1, ties kept) of query q and net nets[i], (Q, len(nets), h)."""
    hidden = idx.shape[1]
    acc = np.empty((hidden, 4), np.uint64)
    sums = np.empty(hidden, np.int32)
    f = np.empty(hidden, np.float32)
    keys = np.empty(hidden, np.int32)
    act = np.empty(hidden, np.int64)
    for i in range(nets.shape[0]):
        t = nets[i]
        for b in range(xw.shape[1]):
            _project_block(xw[region[t], b], idx[t], acc)
            for lane in range(min(LANES, n_queries - b * LANES)):
                _lane_sums(acc, lane, sums)
                c = _active_units(sums, center[t], centered, n_active, f, keys, act)
                row = out[b * LANES + lane, i]
                row[:] = 0
                for j in range(c):
                    row[act[j]] = 1
    return out


@njit(**_OPTS)
def votes_from_codes(o, wq, scale, k, out):
    """The vote of queries whose codes are known, o (Q, T, h) int8: :func:`votes` from its second step."""
    n_queries, n_nets, hidden = o.shape
    n_places = wq.shape[2]
    k = min(k, n_places)
    act = np.empty(hidden, np.int64)
    a = np.empty(n_places, np.int16)
    logits, e, gmax, cand, vals = vote_scratch(n_places)
    out[:] = 0.0
    for t in range(n_nets):
        for q in range(n_queries):
            c = 0
            for j in range(hidden):
                act[c] = j
                c += 1 if o[q, t, j] else 0
            _add_rows(wq[t], act, c, a)
            _vote_row(a, scale[t], k, logits, e, gmax, cand, vals, out[q])
    return out


@njit(**_OPTS)
def int_logits_of_codes(o, wq, out):
    """out[q, t] = Wq O of known codes o (Q, T, h) int8, (Q, T, N) int16, exact."""
    n_queries, n_nets, hidden = o.shape
    act = np.empty(hidden, np.int64)
    for t in range(n_nets):
        for q in range(n_queries):
            c = 0
            for j in range(hidden):
                act[c] = j
                c += 1 if o[q, t, j] else 0
            _add_rows(wq[t], act, c, out[q, t])
    return out


@njit(**_OPTS)
def _row_max(v):
    """max(v), eight independent running maxima (the comparisons overlap)."""
    n = v.shape[0]
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = v[0]
    body = n - n % 8
    for i in range(0, body, 8):
        m0 = max(m0, v[i])
        m1 = max(m1, v[i + 1])
        m2 = max(m2, v[i + 2])
        m3 = max(m3, v[i + 3])
        m4 = max(m4, v[i + 4])
        m5 = max(m5, v[i + 5])
        m6 = max(m6, v[i + 6])
        m7 = max(m7, v[i + 7])
    for i in range(body, n):
        m0 = max(m0, v[i])
    return max(max(max(m0, m1), max(m2, m3)), max(max(m4, m5), max(m6, m7)))


@njit(**_OPTS)
def _row_sum(v):
    """sum(v) in float64 over eight fixed lanes, then pairwise."""
    n = v.shape[0]
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    body = n - n % 8
    for i in range(0, body, 8):
        s0 += v[i]
        s1 += v[i + 1]
        s2 += v[i + 2]
        s3 += v[i + 3]
        s4 += v[i + 4]
        s5 += v[i + 5]
        s6 += v[i + 6]
        s7 += v[i + 7]
    for i in range(body, n):
        s0 += v[i]
    return ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))


@njit(**_OPTS)
def softmax_grad(logits, own, inv_batch, e):
    """Cross-entropy step on one net's logits (row r = a place of the batch, own[r] its own output):
    returns the summed loss and overwrites the logits with d(batch-mean loss)/d logits,
    (softmax - onehot) * inv_batch. exp is :func:`service.vpr._kernels.exp_below`."""
    n_rows, n_places = logits.shape
    loss = 0.0
    for r in range(n_rows):
        row = logits[r]
        m = _row_max(row)
        exp_below(row, m, e)
        z = _row_sum(e)
        p = own[r]
        loss += np.log(z) - (np.float64(row[p]) - np.float64(m))
        s = np.float32(inv_batch / z)
        for i in range(n_places):
            row[i] = e[i] * s
        row[p] -= np.float32(inv_batch)
    return loss
