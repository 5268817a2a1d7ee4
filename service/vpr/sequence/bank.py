"""SIC's per-technique state and theta search (thesis ch. 5.1.1, Eq. 5.1 and 5.3): ring buffers of the
last F+1 similarity vectors (or their kept candidate sets) of each technique, and the search of the K
best candidates' theta over them; the parameters that shape that search (K, F, W, the clip, the fill,
candidate sets, predicted places) with the tuning-block measurements that chose their defaults.

``sic.py`` builds the choice rules, the confidence and the reliability flag on top (:class:`SICCore`);
its module docstring describes the implementation (what is O(N), what is O(K F W)).
"""
from __future__ import annotations

import functools
import threading
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..candidates import Candidates
from . import _kernels as _k
from .base import N_RANKED

#: The thesis's SIC / MuSIC parameters (ch. 5.2.3: K = 200, F = 20 "for fair comparison with
#: SeqSLAM", W = 1), its choice rule (the largest theta_m, ch. 5.1.2) and its confidence (theta_m,
#: Eq. 5.2): ``;preset=thesis``.
THESIS = {"k": 200, "f": 20, "w": 1, "rule": "theta", "confidence": "theta", "clip": "none", "predict": False}
#: The defaults, chosen on the Nordland tuning block (places 0..999, winter vs summer, tolerance 1;
#: RegionDrosoNet (its default vote), HOG, SAD) by ``benchmarks/tuning/sequence.py`` one choice at a
#: time, each JSON in ``benchmarks/results/tuning/`` holding the grid and the rule fixed before the
#: run; objective MuSIC R@1 + mean SIC R@1 (``fw.json``: the smallest F within 0.01 of the best). With
#: clip and prediction on, F / W = 1 (MuSIC, SIC RegionDrosoNet / HOG / SAD): 20 0.875 (0.863 / 0.867 /
#: 0.191), 40 0.964 (0.942 / 0.953 / 0.836), 60 0.984 (0.958 / 0.967 / 0.905), 80 0.984 (0.977 /
#: 0.967 / 0.971), 100 0.984 (0.977 / 0.967 / 1.000); W = 2 loses at every F (MuSIC <= 0.56). K: 200
#: requested, capped at the clip's M (below).
DEFAULT_K = 200
DEFAULT_F = 80
DEFAULT_W = 1
DIRECTIONS = ("forward", "both")
#: ``candidates=None`` (the default): maps of up to this many places keep whole vectors (exact; the
#: F+1 stored vectors of a technique are 81 x N float32, 6.5 MB at N = 20 000), larger maps keep
#: :data:`DEFAULT_CANDIDATES` places per frame (``candidates.py``). With ``clip="floor"`` M is also
#: the whole vectors' clip and K's cap, so both compute the same method. Chosen on the tuning block
#: (``candidates.json``: the smallest M within 0.005 of the best objective), MuSIC / mean SIC R@1:
#: M = 50 0.992 / 0.977, 100 0.993 / 0.972, 200 0.993 / 0.972, 400 0.993 / 0.967.
KEEP_WHOLE_UP_TO = 20_000
DEFAULT_CANDIDATES = 50


#: How SIC reads a window that holds no kept place of a stored candidate set: ``"expected"``, the
#: expected maximum of its places under a normal model of the places not kept (their mean and std
#: follow exactly from the vector's moments and the kept values), capped at the floor; or
#: ``"floor"``, the floor itself (an upper bound). Measured by ``benchmarks/sequence_candidates.py``
#: (both), first on the corridor set: SIC(HOG) with 20 of 111 places kept, VPR-Bench AUC 0.876 with
#: the floor, 0.965 expected, 0.949 with whole vectors (same K; R@1 equal).
FILLS = ("expected", "floor")
FILL = "expected"


def expected_maxima(n: int) -> np.ndarray:
    """E[max of k standard normal draws] for k = 0 .. n (0 for k <= 1), exact to about 1e-9:
    ``integral of x k phi(x) Phi(x)^(k-1) dx`` by the trapezoidal rule on [-12, 12] (the integrand
    is smooth and vanishes there). Blom's approximation ``inv_cdf((k - 0.375) / (k + 0.25))``, used
    before, is off by +0.025 at k = 2 and +0.023 at k = 3, the window sizes of W = 1. Computed once
    per ``n`` (every SIC reset asks; a server resets a session per robot that connects)."""
    return _expected_maxima(int(n)).copy()


@functools.lru_cache(maxsize=64)
def _expected_maxima(n: int) -> np.ndarray:
    from scipy.special import ndtr

    x = np.linspace(-12.0, 12.0, 24001)
    phi = np.exp(-0.5 * x * x) / np.sqrt(2.0 * np.pi)
    cdf = ndtr(x)
    dx = x[1] - x[0]
    out = np.zeros(n + 1, dtype=np.float64)
    for k in range(2, n + 1):
        f = x * k * phi * cdf ** (k - 1)
        out[k] = float((f.sum() - 0.5 * (f[0] + f[-1])) * dx)
    return out


#: How SIC reads a stored frame's values far below its best ones (one method at every map size):
#: ``"floor"`` raises every value below the frame's M-th largest (M = ``candidates``, or
#: :data:`DEFAULT_CANDIDATES` on whole vectors) to that value, so the whole-vector kernel and the
#: candidate-set kernel (whose windows with no kept place read the floor) compute exactly the same
#: theta; ``"none"`` is the thesis's raw z-scores (Eq. 5.3), and candidate sets then approximate it
#: with :data:`FILL`. Chosen on the tuning block (``clip.json``; whole vectors, M = 200, the old
#: F = 80 zmargin): MuSIC 0.965 either way, SIC RegionDrosoNet / HOG / SAD 0.906 / 0.840 / 0.830
#: unclipped, 0.907 / 0.918 / 0.836 clipped (a window far below the frame's best says only "not
#: here", and its depth was noise).
#: ``hold=True``: a frame the caller says carries no evidence (``evidence.py``) is not matched: the
#: previous place is held (:meth:`SICCore._held`). ``hold=False`` (the default): it is matched and
#: stored as any frame, and only the reliability flag and A-MuSIC's selection and t-test leave it
#: out. Chosen on the tuning block (``evidence.json``).
DEFAULT_HOLD = False
CLIPS = ("none", "floor")
DEFAULT_CLIP = "floor"
#: ``predict=True``: each frame's candidates also hold the places the sequence predicts (the
#: technique's previous match + 1 +- W), so SIC can recover a true place that fell out of the
#: current frame's top K (fog, snow) on its history alone. The thesis scores only the current top K
#: (``predict=False``). Chosen on the tuning block (``predict.json``): MuSIC 0.965 -> 0.984, SIC
#: RegionDrosoNet 0.907 -> 0.977, HOG 0.918 -> 0.967, SAD 0.836 -> 0.971.
DEFAULT_PREDICT = True


_SCRATCH = threading.local()


def _scratch(n: int) -> np.ndarray:
    """The kept-set kernel's scratch vector of ``n`` float32, all -inf between frames (the kernel
    restores that before it returns), so one per thread serves every session: not state."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or buf.shape[0] < n:
        buf = _SCRATCH.buf = np.full(n, -np.inf, dtype=np.float32)
    return buf[:n]


def resolve_candidates(candidates: int | None, n_places: int) -> int:
    """Places kept per stored frame for a map of ``n_places``: 0 means whole vectors."""
    if candidates is None:
        return 0 if n_places <= KEEP_WHOLE_UP_TO else DEFAULT_CANDIDATES
    if int(candidates) < 0:
        raise ValueError(f"candidates must be >= 0 (0: keep whole vectors), got {candidates}")
    return int(candidates) if int(candidates) < n_places else 0


@dataclass
class SICFrame:
    """SIC's output for the techniques scored on one frame (arrays are indexed like ``present``)."""

    present: np.ndarray        # (P,) technique indices in the bank
    match: np.ndarray          # (P,) place index m (after refinement if enabled)
    theta_m: np.ndarray        # (P,) theta of m (Eq. 5.2), float64
    n_frames: np.ndarray       # (P,) history frames that contributed (1 .. F+1)
    standing: np.ndarray       # (P,) (theta_m - mean) / std over the K candidates
    margin: np.ndarray         # (P,) theta_m - best theta more than 2W+2 places away
    ranked: np.ndarray         # (P, <=10) candidates by decreasing theta (refined match first)
    informative: np.ndarray    # (P,) False for a constant vector with no usable history
    degenerate: np.ndarray     # (P,) True for a constant vector
    theta_sd: np.ndarray       # (P,) std of theta over the K candidates
    current: np.ndarray        # (P,) the current frame's own term (f = 0) of theta_m


class SICBank:
    """Ring buffers and the theta search for ``n_techniques`` techniques over N places.

    Storage per technique: the last F+1 raw vectors (float32), each with its mean and std (Eq. 5.3
    is applied when a value is gathered: ``(max - mu) / sigma``, exact because the window maximum
    commutes with the positive affine z-scoring), and -- only while N < K * (F+1) * directions,
    where it is cheaper -- the sliding-window maxima of each stored vector. Whichever way the window
    maximum is obtained it is the same float32 value, so both paths give identical theta.
    """

    def __init__(self, n_places: int, n_techniques: int, k: int = DEFAULT_K, f: int = DEFAULT_F,
                 w: int = DEFAULT_W, refine: bool = False, directions: str = "forward",
                 candidates: int = 0, clip: str = "none", clip_places: int = DEFAULT_CANDIDATES,
                 predict: bool = False) -> None:
        if n_places < 1:
            raise ValueError("n_places must be >= 1")
        if n_techniques < 1:
            raise ValueError("need at least one technique")
        if int(k) < 1 or int(f) < 0 or int(w) < 0:
            raise ValueError(f"SIC needs K >= 1, F >= 0, W >= 0 (got K={k}, F={f}, W={w})")
        if directions not in DIRECTIONS:
            raise ValueError(f"directions must be one of {DIRECTIONS}, got {directions!r}")
        if clip not in CLIPS:
            raise ValueError(f"clip must be one of {CLIPS}, got {clip!r}")
        self.clip = clip
        self.predict = bool(predict)
        self.n_places = int(n_places)
        self.n_techniques = int(n_techniques)
        self.k_requested = int(k)
        #: places kept per stored frame (0: the whole vector); keeping N or more is keeping all
        self.M = resolve_candidates(int(candidates), self.n_places)
        #: whole vectors clipped at their ``clip_m``-th largest value (0: not clipped)
        self.clip_m = int(self.M or clip_places) if clip == "floor" else 0
        # K is capped at the places kept -- and, clipped, at the clip's places, so that whole vectors and
        # candidate sets search the same candidates (one method at every size)
        self.K = min(int(k), self.n_places, self.M or self.n_places, self.clip_m or self.n_places)
        self.F = int(f)
        self.W = int(w)
        self.refine = bool(refine)
        self.directions = directions
        n_dir = 2 if directions == "both" else 1
        #: precompute window maxima per stored vector (O(N (2W+1))) only when that is cheaper than
        #: taking them per candidate (O(K (F+1) (2W+1) directions))
        self.use_wmax = not self.M and self.W > 0 and self.n_places < self.K * (self.F + 1) * n_dir
        self.reset()

    @property
    def kept(self) -> bool:
        """Stored frames are candidate sets (``candidates.py``) rather than whole vectors."""
        return self.M > 0

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        T, F1, N, W, M = self.n_techniques, self.F + 1, self.n_places, self.W, self.M
        if M:
            self.kids = np.zeros((T, F1, M), dtype=np.int32)
            self.kvals = np.zeros((T, F1, M), dtype=np.float32)
            self.kcount = np.zeros((T, F1), dtype=np.int64)
            self.kfloor = np.zeros((T, F1), dtype=np.float32)
            self.krest = np.zeros((T, F1, 2), dtype=np.float64)
        else:
            self.raw = np.zeros((T, F1, N), dtype=np.float32)
            self.cfloor = np.full((T, F1), -np.inf, dtype=np.float32)
            self.wmax = np.zeros((T, F1, N + 2 * W) if self.use_wmax else (1, 1, 1), dtype=np.float32)
        self.mu = np.zeros((T, F1), dtype=np.float64)
        self.sd = np.zeros((T, F1), dtype=np.float64)   # 0 = constant vector (contributes nothing)
        self.frame_of = np.full((T, F1), -1, dtype=np.int64)
        # per-frame scratch and outputs (not state)
        self.last_match = np.full(T, -1, dtype=np.int64)  # each technique's match on frame last_frame
        self.last_frame = np.full(T, -1, dtype=np.int64)
        self._before: tuple[np.ndarray, np.ndarray, int] | None = None  # last matches before frame t
        self._cand = np.empty(self.K + 2 * W + 1, dtype=np.int64)
        self._theta = np.empty(self.K + 2 * W + 1)
        self._stats = np.empty((T, 8))
        self._ranked = np.empty((T, min(N_RANKED, self.K)), dtype=np.int64)
        self._flags = np.empty(T, dtype=np.int64)
        if FILL not in FILLS:
            raise ValueError(f"sic.FILL must be one of {FILLS}, got {FILL!r}")
        self._emax = expected_maxima(2 * W + 1) if FILL == "expected" and self.clip == "none" else np.zeros(0)

    @property
    def _STATE(self) -> tuple[str, ...]:
        if self.M:
            return ("kids", "kvals", "kcount", "kfloor", "krest", "mu", "sd", "frame_of", "last_match", "last_frame")
        return ("raw", "cfloor", "wmax", "mu", "sd", "frame_of", "last_match", "last_frame")

    def state_arrays(self, copy: bool = True) -> dict[str, np.ndarray]:
        """The state's arrays: copies, or with ``copy=False`` the live buffers themselves (valid only
        while nothing steps the bank: a caller holding it still writes them out row by row). Every
        array but ``frame_of`` whose first two axes are (technique, slot) is a ring buffer: row
        ``[t, s]`` holds the frame ``frame_of[t, s]`` (-1: none since the last reset), and a row
        changes only when a new frame is stored into its slot."""
        return {name: getattr(self, name).copy() if copy else getattr(self, name) for name in self._STATE}

    def load_state_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        if not self.M and "cfloor" not in arrays and "raw" in arrays:
            # a state saved before the clip existed: its stored frames are unclipped
            arrays = {**arrays, "cfloor": np.full_like(self.cfloor, -np.inf)}
        if "last_match" not in arrays:  # saved before predicted places: no previous match known
            arrays = {**arrays, "last_match": np.full_like(self.last_match, -1),
                      "last_frame": np.full_like(self.last_frame, -1)}
        missing = [name for name in self._STATE if name not in arrays]
        if missing:
            raise ValueError(f"SIC state is missing {missing} (saved with a different candidates setting?)")
        for name in self._STATE:
            cur = getattr(self, name)
            new = np.asarray(arrays[name], dtype=cur.dtype)
            if new.shape != cur.shape:
                raise ValueError(f"SIC state {name} has shape {new.shape}, expected {cur.shape} "
                                 "(different N, K, F, W or directions?)")
        for name in self._STATE:
            setattr(self, name, np.array(arrays[name], dtype=getattr(self, name).dtype))
        self._before = None

    # -- one frame ---------------------------------------------------------------------------
    def observe(self, t: int, present: Sequence[int], vectors: Sequence[np.ndarray | Candidates],
                history: int | None = None) -> SICFrame:
        """Store the frame-``t`` vectors of the techniques ``present`` and run Eq. 5.1 / 5.2.

        ``vectors[i]``: finite float32/float64 vector of length N for technique ``present[i]``, or
        (with ``candidates``) its checked :class:`Candidates`. Frames must come in increasing ``t``;
        a technique may skip frames. ``history``: theta sums at most this many frames (the current
        one included; default all F + 1). Observing frame t again with the same vectors is idempotent
        but for the techniques' last matches, which the last call sets.
        """
        h = self.F + 1 if history is None else max(1, int(history))
        before = self._before
        if before is not None and before[2] == t:  # frame t again: from the last matches before it
            self.last_match[:], self.last_frame[:] = before[0], before[1]
        else:
            self._before = (self.last_match.copy(), self.last_frame.copy(), t)
        if self.M:
            return self._observe_kept(t, present, vectors, h)
        dense = [v.dense() if isinstance(v, Candidates) else v for v in vectors]
        return self._observe_whole(t, present, dense, h)

    def _observe_whole(self, t: int, present: Sequence[int], vectors: Sequence[np.ndarray], h: int) -> SICFrame:
        N, K = self.n_places, self.K
        P = len(present)
        stats, ranked, flags = self._stats[:P], self._ranked[:P], self._flags[:P]
        cand, theta, both = self._cand, self._theta, self.directions == "both"
        raw, wmax, mu, sd, frame_of = self.raw, self.wmax, self.mu, self.sd, self.frame_of
        for i in range(P):
            v = vectors[i]
            if K < N:
                # ascending place order: the history reads then walk each stored vector forward
                # (the results do not depend on the order)
                cand[:K] = np.sort(_k.top_k_indices(v, K))
            floor = -np.inf
            if 0 < self.clip_m < N:
                top = cand[:K] if self.clip_m == K else _k.top_k_indices(v, self.clip_m)
                floor = float(np.float32(v[top].min()))
            k = self._with_predicted(int(present[i]), int(t), K)
            flags[i] = _k.sic_frame(v, int(present[i]), int(t), k, self.F, self.W, both, self.refine,
                                    self.use_wmax, raw, wmax, mu, sd, frame_of, cand, theta,
                                    ranked[i], stats[i], np.float32(floor), self.cfloor, h)
            self.last_match[present[i]], self.last_frame[present[i]] = int(stats[i, 0]), int(t)
        degenerate = flags >= 1
        match = stats[:, 0].astype(np.int64)
        if K < N_RANKED or self.refine:
            ranked = self._finish_ranked(ranked, match, vectors, degenerate)
        else:
            ranked = ranked.copy()
        return SICFrame(np.asarray(present, dtype=np.int64), match, stats[:, 1].copy(),
                        stats[:, 2].astype(np.int64), stats[:, 3].copy(), stats[:, 4].copy(),
                        ranked, flags != 2, degenerate, stats[:, 5].copy(), stats[:, 6].copy())

    def _observe_kept(self, t: int, present: Sequence[int], vectors: Sequence[np.ndarray | Candidates],
                      h: int) -> SICFrame:
        """:meth:`observe` over candidate sets: each frame is stored as its M best places
        (``candidates.py``); a whole vector is reduced first (O(N), exact)."""
        M, K = self.M, self.K
        P = len(present)
        stats, ranked, flags = self._stats[:P], self._ranked[:P], self._flags[:P]
        kept: list[Candidates] = []
        for i in range(P):
            c = vectors[i]
            if not isinstance(c, Candidates):
                c = Candidates.from_vector(c, M)
            elif c.size > M:  # more than asked for: keep the M best
                top = np.sort(np.argpartition(c.values, c.size - M)[c.size - M:])
                c = Candidates(c.ids[top], c.values[top], c.n_places, c.mean, c.std, float(c.values[top].min()))
            kept.append(c)
            k = min(K, c.size)
            cand = self._cand
            if k < c.size:
                cand[:k] = np.sort(c.ids[np.argpartition(c.values, c.size - k)[c.size - k:]])
            else:
                cand[:k] = c.ids
            if k < self.n_places:
                k = self._with_predicted(int(present[i]), int(t), k)
            flags[i] = _k.sic_frame_kept(c.ids, c.values, c.mean, c.std, np.float32(c.floor), int(present[i]),
                                         int(t), k, self.F, self.W, self.directions == "both", self.refine,
                                         self.n_places, self.kids, self.kvals, self.kcount, self.kfloor,
                                         self.krest, self.mu, self.sd, self.frame_of, cand, self._theta,
                                         ranked[i], stats[i], _scratch(self.n_places), self._emax, h)
            self.last_match[present[i]], self.last_frame[present[i]] = int(stats[i, 0]), int(t)
        degenerate = flags >= 1
        match = stats[:, 0].astype(np.int64)
        if K < N_RANKED or self.refine or bool((stats[:, 7] < N_RANKED).any()):
            ranked = self._finish_ranked(ranked, match, kept, degenerate)
        else:
            ranked = ranked.copy()
        return SICFrame(np.asarray(present, dtype=np.int64), match, stats[:, 1].copy(),
                        stats[:, 2].astype(np.int64), stats[:, 3].copy(), stats[:, 4].copy(),
                        ranked, flags != 2, degenerate, stats[:, 5].copy(), stats[:, 6].copy())

    def hold(self, t: int, shift: int) -> None:
        """Frame ``t`` passes with nothing stored: the techniques that matched frame t - 1 keep their
        match moved ``shift`` places forward, as their match of frame t (for the predicted places)."""
        on = self.last_frame == t - 1
        self.last_match[on] = np.minimum(self.last_match[on] + int(shift), self.n_places - 1)
        self.last_frame[on] = t
        self._before = None

    def _with_predicted(self, p: int, t: int, k: int) -> int:
        """With ``predict``: add to the k candidates in ``self._cand`` (increasing) the places the
        sequence predicts, technique p's previous match + 1 +- W (when it matched frame t - 1), so a
        true place outside the current frame's top K can still win on its history. Returns the new
        count; ``self._cand[:count]`` stays increasing and without repeats."""
        if not self.predict or k >= self.n_places or self.last_frame[p] != t - 1 or self.last_match[p] < 0:
            return k
        nxt = min(int(self.last_match[p]) + 1, self.n_places - 1)
        extra = np.arange(max(0, nxt - self.W), min(self.n_places - 1, nxt + self.W) + 1)
        merged = np.union1d(self._cand[:k], extra)
        self._cand[:merged.size] = merged
        return int(merged.size)

    def _finish_ranked(self, ranked: np.ndarray, match: np.ndarray, vectors,
                       degenerate: np.ndarray) -> np.ndarray:
        """Refined match first; pad to 10 with the best current similarities when K < 10."""
        n_out = min(N_RANKED, self.n_places)
        out = np.full((len(match), n_out), -1, dtype=np.int64)
        for i in range(len(match)):
            seq = [int(match[i])] + [int(c) for c in ranked[i] if c != match[i] and c >= 0]
            if len(seq) < n_out and not degenerate[i]:
                x = vectors[i]
                if isinstance(x, Candidates):
                    order = np.lexsort((x.ids, -x.values))[:n_out + len(seq)]
                    extra = x.ids[order]
                else:
                    extra = np.argsort(-np.asarray(x), kind="stable")[:n_out + len(seq)]
                seen = set(seq)
                seq += [int(c) for c in extra if c not in seen]
            out[i, :min(len(seq), n_out)] = seq[:n_out]
        return out
