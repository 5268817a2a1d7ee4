"""Compiled (numba) inner loop of SIC (thesis Eq. 5.1-5.3): one technique, one frame.

``sic_frame`` stores the new vector in the technique's ring buffer, takes its K best places, sums
the z-scored window maxima of the last F+1 frames along each candidate's trajectory, and ranks the
candidates. Per frame it reads the vector a few times (mean, std, copy, top-K: O(N)) and does
O(K (F+1) (2W+1)) work for the search -- or O(N (2W+1)) for the window maxima when that is smaller
-- never O(N F). ``sic_frame_kept`` is the same frame over candidate sets (``..candidates``): O(M)
per frame and O(M + K W) per frame of history, whatever N. See ``sic.py`` for the definition and
the decisions. Every kernel releases the GIL (``nogil``): a server steps many robots' sessions at
once, and the kernels touch only their own arrays (each session's own, under its lock).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..candidates import moments as _stats


@njit(cache=True, nogil=True, inline="always")
def _better(v, i, j):
    """Place i ranks before place j: larger value, ties to the lower index."""
    return v[i] > v[j] or (v[i] == v[j] and i < j)


@njit(cache=True, nogil=True)
def _sift(v, heap, pos, k):
    while True:
        left = 2 * pos + 1
        if left >= k:
            return
        c = left
        right = left + 1
        if right < k and _better(v, heap[left], heap[right]):
            c = right  # the worse child
        if _better(v, heap[pos], heap[c]):
            tmp = heap[pos]
            heap[pos] = heap[c]
            heap[c] = tmp
            pos = c
        else:
            return


@njit(cache=True, nogil=True)
def topk(v, n, k, out, shift):
    """out[:k] = the k best of v[:n] (any order) + shift; a min-heap whose root is the worst kept."""
    for i in range(k):
        out[i] = i
    for start in range(k // 2 - 1, -1, -1):
        _sift(v, out, start, k)
    for i in range(k, n):
        if _better(v, i, out[0]):
            out[0] = i
            _sift(v, out, 0, k)
    if shift != 0:
        for i in range(k):
            out[i] += shift


@njit(cache=True, nogil=True)
def _window_max(row, c, W, N):
    lo = c - W
    if lo < 0:
        lo = 0
    hi = c + W
    if hi > N - 1:
        hi = N - 1
    m = row[lo]
    for j in range(lo + 1, hi + 1):
        if row[j] > m:
            m = row[j]
    return m


@njit(cache=True, nogil=True)
def _sliding_max(row, W, out):
    """out[e] = max(row[e-2W .. e] clipped to [0, N-1]) for e in [0, N+2W): the window maximum
    around place e - W, for the extended centres -W .. N-1+W (van Herk / Gil-Werman, O(N))."""
    N = row.shape[0]
    w = 2 * W + 1
    L = N + 4 * W  # row padded with 2W -inf on each side
    pref = np.empty(L, dtype=row.dtype)
    suf = np.empty(L, dtype=row.dtype)
    ninf = -np.inf
    for i in range(L):
        j = i - 2 * W
        x = row[j] if 0 <= j < N else ninf
        pref[i] = x if i % w == 0 else max(pref[i - 1], x)
    for i in range(L - 1, -1, -1):
        j = i - 2 * W
        x = row[j] if 0 <= j < N else ninf
        suf[i] = x if (i % w == w - 1 or i == L - 1) else max(suf[i + 1], x)
    # out[e] covers padded positions [e, e + 2W]
    for e in range(N + 2 * W):
        out[e] = max(suf[e], pref[e + 2 * W])


# reassociation only (no "nnan"/"ninf"): the sum vectorises and NaN/inf still propagate
@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def finite_sum(v):
    """Sum of v in float64; non-finite iff v holds a NaN or an inf (or the sum overflows)."""
    s = 0.0
    for i in range(v.shape[0]):
        s += v[i]
    return s


def top_k_indices(v: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest values of v (any order; the same set as numpy's argpartition for
    distinct values, and deterministic). For long vectors a threshold from a strided sample first
    keeps the candidates (one vectorised comparison), and argpartition then runs on
    those few; if the sample's threshold keeps fewer than k, the full argpartition is used."""
    n = v.shape[0]
    if k >= n:
        return np.arange(n)
    if n < 20000:
        return np.argpartition(v, n - k)[n - k:]
    step = max(1, n // (16 * k))
    sample = v[::step]
    m = sample.shape[0]
    r = min(m, int(m * k / n * 2) + 8)       # twice the expected rank of the k-th value, plus slack
    thr = np.partition(sample, m - r)[m - r]
    idx = np.flatnonzero(v >= thr)
    count = idx.shape[0]
    if count < k:
        return np.argpartition(v, n - k)[n - k:]
    return idx[np.argpartition(v[idx], count - k)[count - k:]]


@njit(cache=True, nogil=True)
def _rank_and_score(theta, cand, cur, K, W, n_fr, ranked_out, stats):
    """Eq. 5.2 and the ranking of the K candidates ``cand`` by their ``theta``: ``ranked_out`` gets the
    best ones, best first (-1 past K); exact ties, common because neighbouring candidates share the
    same window maxima, go to the better current similarity ``cur``, then to the lower place.
    ``stats[1:6]`` get theta_m, the frames counted ``n_fr``, and the calibrated scores of ``music.py``
    (standing, margin, std of theta). Returns the position of the best candidate in ``cand``."""
    n_rank = min(ranked_out.shape[0], K)
    for r in range(ranked_out.shape[0]):
        ranked_out[r] = -1
    taken = np.zeros(K, dtype=np.bool_)
    first = -1
    for r in range(n_rank):
        b = -1
        for i in range(K):
            if taken[i]:
                continue
            if b < 0 or theta[i] > theta[b]:
                b = i
            elif theta[i] == theta[b] and (cur[i] > cur[b] or (cur[i] == cur[b] and cand[i] < cand[b])):
                b = i
        taken[b] = True
        ranked_out[r] = cand[b]
        if r == 0:
            first = b
    best = cand[first]
    th_m = theta[first]
    tm = 0.0
    for i in range(K):
        tm += theta[i]
    tm /= K
    tv = 0.0
    tmin = theta[0]
    far = -np.inf
    for i in range(K):
        d = theta[i] - tm
        tv += d * d
        if theta[i] < tmin:
            tmin = theta[i]
        if abs(cand[i] - best) > 2 * W + 2 and theta[i] > far:
            far = theta[i]
    tsd = math.sqrt(tv / K)
    if far == -np.inf:
        far = tmin
    stats[1] = th_m
    stats[2] = n_fr
    stats[3] = (th_m - tm) / tsd if tsd > 0.0 else 0.0
    stats[4] = th_m - far
    stats[5] = tsd
    return first


@njit(cache=True, nogil=True)
def sic_frame(v, p, t, K, F, W, both, refine, use_wmax, raw, wmax, mu, sd, frame_of,
              cand, theta, ranked_out, stats, floor, cfloor, history):
    """One frame of SIC for technique p. ``cand`` holds the K best places of v on entry (the caller
    takes them with numpy's argpartition, faster than a heap here); for a constant vector they are
    replaced. Returns 0 (normal), 1 (constant vector, candidates from the
    previous frame) or 2 (constant vector, no usable history). ``stats`` receives
    [match, theta_m, n_frames, standing, margin, std(theta), f=0 term of theta_m]; ``ranked_out`` the top candidates.
    ``floor``: the clip of this frame (its M-th largest value, or -inf for none), kept in ``cfloor``;
    every window maximum read from a stored frame is raised to that frame's clip. ``history``: sum
    over at most this many frames (the current one included; F + 1 for the whole of Eq. 5.1)."""
    N = v.shape[0]
    F1 = F + 1
    slot = t % F1

    # Eq. 5.3 statistics
    m_, sd_ = _stats(v)
    degenerate = not (sd_ > 1e-12 * abs(m_)) or sd_ == 0.0

    # store the frame
    for i in range(N):
        raw[p, slot, i] = v[i]
    mu[p, slot] = m_
    sd[p, slot] = 0.0 if degenerate else sd_
    frame_of[p, slot] = t
    cfloor[p, slot] = floor
    if use_wmax:
        _sliding_max(raw[p, slot], W, wmax[p, slot])

    # the K candidates
    flags = 0
    if K >= N:
        for i in range(K):
            cand[i] = i
        if degenerate:
            flags = 1
    elif not degenerate:
        pass  # the caller's top-K
    else:
        prev = (t - 1) % F1
        if t >= 1 and F >= 1 and frame_of[p, prev] == t - 1 and sd[p, prev] > 0.0:
            # the previous frame's best places, moved one place forward (sequential assumption)
            topk(raw[p, prev], N - 1, K, cand, 1)
            cand[:K].sort()  # increasing, as the caller's top-K (sums over the candidates in one order)
            flags = 1
        else:
            for i in range(K):
                cand[i] = i
            flags = 2

    # Eq. 5.1
    for i in range(K):
        theta[i] = 0.0
    back = np.zeros(K if both else 1)
    n_fr = 0
    for f in range(min(F1, history)):
        tf = t - f
        if tf < 0:
            break
        sl = tf % F1
        if frame_of[p, sl] != tf:
            continue
        n_fr += 1
        sdf = sd[p, sl]
        if sdf == 0.0:
            continue  # a constant vector carries no evidence
        mf = mu[p, sl]
        row = raw[p, sl]
        fl = cfloor[p, sl]
        for i in range(K):
            c = cand[i] - f
            if c + W >= 0:
                if use_wmax:
                    x = wmax[p, sl, c + W]
                else:
                    x = _window_max(row, c, W, N)
                theta[i] += (float(max(x, fl)) - mf) / sdf
            if both:
                c = cand[i] + f
                if c - W <= N - 1:
                    if use_wmax:
                        x = wmax[p, sl, c + W]
                    else:
                        x = _window_max(row, c, W, N)
                    back[i] += (float(max(x, fl)) - mf) / sdf
    if both:
        for i in range(K):
            if back[i] > theta[i]:
                theta[i] = back[i]

    # Eq. 5.2, the ranking and the calibrated scores
    cur = np.empty(K)
    for i in range(K):
        cur[i] = max(v[cand[i]], floor)  # clipped as the stored frame is (a kept set reads the floor)
    best = cand[_rank_and_score(theta, cand, cur, K, W, n_fr, ranked_out, stats)]

    match = best
    if refine and W > 0 and not degenerate:
        lo = max(best - W, 0)
        hi = min(best + W, N - 1)
        match = lo
        for j in range(lo + 1, hi + 1):
            if v[j] > v[match]:
                match = j
    stats[0] = match
    # the current frame's own term (f = 0) of theta_m
    if degenerate:
        stats[6] = 0.0
    else:
        stats[6] = (float(max(_window_max(raw[p, slot], best, W, N), floor)) - m_) / sd_
    return flags


# -- candidate sets (``candidates.py``): each stored frame is its M best places, sorted by place --

@njit(cache=True, nogil=True)
def _lower_bound(ids, n, x):
    """The first position in ids[:n] (increasing) whose id is >= x."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) >> 1
        if ids[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def _kept_window_max(ids, vals, n, floor, c, W, N):
    """max over the window [c-W, c+W] (clipped to [0, N-1]) of a candidate set: exact when a kept
    place lies in the window (every other place is <= floor <= every kept value), the floor
    otherwise. Used for the current frame's own term, whose window holds the kept match."""
    lo = c - W
    if lo < 0:
        lo = 0
    hi = c + W
    if hi > N - 1:
        hi = N - 1
    j = _lower_bound(ids, n, lo)
    m = floor
    while j < n and ids[j] <= hi:
        if vals[j] > m:
            m = vals[j]
        j += 1
    return m


@njit(cache=True, nogil=True)
def _kept_value(ids, vals, n, floor, c):
    j = _lower_bound(ids, n, c)
    if j < n and ids[j] == c:
        return vals[j]
    return floor


@njit(cache=True, nogil=True, inline="always")
def _fill(c, W, N, rm, rs, floor, emax):
    """The value of a window holding no kept place: the expected maximum of its n places drawn from
    the places not kept (``rm + emax[n] * rs``), never above the floor. ``emax`` empty: the floor."""
    if emax.shape[0] == 0:
        return floor
    lo = c - W
    if lo < 0:
        lo = 0
    hi = c + W
    if hi > N - 1:
        hi = N - 1
    n = hi - lo + 1
    if n >= emax.shape[0]:
        n = emax.shape[0] - 1
    x = rm + emax[n] * rs
    return x if x < floor else floor


@njit(cache=True, nogil=True)
def sic_frame_kept(ids_in, vals_in, mean, std, floor, p, t, K, F, W, both, refine, N,
                   kids, kvals, kcount, kfloor, krest, mu, sd, frame_of, cand, theta, ranked_out, stats, scratch,
                   emax, history):
    """``sic_frame`` over candidate sets: the frame arrives as its kept places ``ids_in`` (increasing)
    with ``vals_in``, the whole vector's ``mean`` / ``std`` and the ``floor``; ``cand[:K]`` holds its
    K best places on entry, increasing. Same flags, ``stats`` and ``ranked_out`` as ``sic_frame``;
    a window holding kept places reads their maximum, one holding none :func:`_fill` (through
    ``scratch``: N float32, all -inf on entry and on return; ``emax``: ``sic.expected_maxima`` or
    empty for the floor); ``krest`` keeps each stored frame's unkept mean and std; ``stats[7]`` receives the number of
    candidates searched (K, or fewer when the frame kept fewer places)."""
    F1 = F + 1
    slot = t % F1
    n_in = ids_in.shape[0]
    degenerate = not (std > 1e-12 * abs(mean)) or std == 0.0

    for i in range(n_in):
        kids[p, slot, i] = ids_in[i]
        kvals[p, slot, i] = vals_in[i]
    kcount[p, slot] = n_in
    kfloor[p, slot] = floor
    # mean and std of the places not kept, from the whole vector's moments (exact for an exact
    # reduction): what a window holding no kept place is filled from
    rest = N - n_in
    if rest > 0:
        s1 = 0.0
        s2 = 0.0
        for i in range(n_in):
            s1 += vals_in[i]
            s2 += float(vals_in[i]) * float(vals_in[i])
        rm = (N * mean - s1) / rest
        rv = (N * (std * std + mean * mean) - s2) / rest - rm * rm
        krest[p, slot, 0] = rm
        krest[p, slot, 1] = math.sqrt(rv) if rv > 0.0 else 0.0
    else:
        krest[p, slot, 0] = floor
        krest[p, slot, 1] = 0.0
    mu[p, slot] = mean
    sd[p, slot] = 0.0 if degenerate else std
    frame_of[p, slot] = t

    flags = 0
    if degenerate:
        prev = (t - 1) % F1
        if t >= 1 and F >= 1 and frame_of[p, prev] == t - 1 and sd[p, prev] > 0.0:
            # the previous frame's best kept places (but the last place), moved one place forward
            n_prev = kcount[p, prev]
            usable = _lower_bound(kids[p, prev], n_prev, N - 1)
            take = min(K, usable)
            if take >= 1:
                topk(kvals[p, prev], usable, take, cand, 0)
                for i in range(take):
                    cand[i] = kids[p, prev, cand[i]] + 1
                cand[:take].sort()
                K = take
                flags = 1
            else:
                flags = 2
        else:
            flags = 2
        if flags == 2:
            K = min(K, n_in)
            for i in range(K):
                cand[i] = ids_in[i]

    for i in range(K):
        theta[i] = 0.0
    back = np.zeros(K if both else 1)
    n_fr = 0
    for f in range(min(F1, history)):
        tf = t - f
        if tf < 0:
            break
        sl = tf % F1
        if frame_of[p, sl] != tf:
            continue
        n_fr += 1
        sdf = sd[p, sl]
        if sdf == 0.0:
            continue
        mf = mu[p, sl]
        rid = kids[p, sl]
        rval = kvals[p, sl]
        rn = kcount[p, sl]
        rfl = kfloor[p, sl]
        rm = krest[p, sl, 0]
        rs = krest[p, sl, 1]
        # the frame's kept values are spread into ``scratch`` (N floats, -inf elsewhere), the windows
        # read from it as from a whole vector (-inf: no kept place, filled), and the M entries
        # cleared again: O(M + K W) per frame of history, no search
        for e in range(rn):
            scratch[rid[e]] = rval[e]
        for i in range(K):
            c = cand[i] - f
            if c + W >= 0:
                # kept values are >= floor >= fill: the max is the kept maximum when the window
                # holds one and the fill otherwise, with no branch to mispredict
                x = max(_window_max(scratch, c, W, N), _fill(c, W, N, rm, rs, rfl, emax))
                theta[i] += (float(x) - mf) / sdf
            if both:
                c = cand[i] + f
                if c - W <= N - 1:
                    x = max(_window_max(scratch, c, W, N), _fill(c, W, N, rm, rs, rfl, emax))
                    back[i] += (float(x) - mf) / sdf
        for e in range(rn):
            scratch[rid[e]] = -np.inf
    if both:
        for i in range(K):
            if back[i] > theta[i]:
                theta[i] = back[i]

    cur = np.empty(K)
    for i in range(K):
        cur[i] = _kept_value(ids_in, vals_in, n_in, floor, cand[i])
    best = cand[_rank_and_score(theta, cand, cur, K, W, n_fr, ranked_out, stats)]

    match = best
    if refine and W > 0 and not degenerate:
        lo = max(best - W, 0)
        hi = min(best + W, N - 1)
        bv = _kept_value(ids_in, vals_in, n_in, floor, best)
        j = _lower_bound(ids_in, n_in, lo)
        while j < n_in and ids_in[j] <= hi:
            if vals_in[j] > bv or (vals_in[j] == bv and ids_in[j] < match):
                bv = vals_in[j]
                match = ids_in[j]
            j += 1
    stats[0] = match
    if degenerate:
        stats[6] = 0.0
    else:
        stats[6] = (float(_kept_window_max(ids_in, vals_in, n_in, floor, best, W, N)) - mean) / std
    stats[7] = K
    return flags
