"""SIC: Sequential Information Consistency (thesis ch. 5.1.1, Eq. 5.1, 5.2 and 5.3).

For the current frame q of one technique, with similarity vectors z-scored on their own (Eq. 5.3,
``S_hat = (S - mu) / sigma`` over the vector), and for each of the K best candidates k of ``S_q``::

    theta_k = sum_{f=0..F} max(S_hat_{q-f}[k-f-W .. k-f+W])           (Eq. 5.1)
    m = argmax_k theta_k,   confidence = theta_m                        (Eq. 5.2)

The window is inclusive and clipped to [0, N-1]; a term whose window is empty (k-f+W < 0), or whose
frame is older than the history or was not scored by this technique, is skipped (adds 0).

Implementation (the search is independent of N for fixed K, thesis Fig. 5.5):

- Each technique keeps a ring buffer of its last F+1 raw vectors (float32) with their mean and std;
  Eq. 5.3 is applied to the few values SIC reads, ``(max - mu) / sigma`` (exact: the window maximum
  commutes with the positive affine z-scoring).
- Per frame the O(N) work is reading the new vector (mean, std, copy into the ring) and its top-K
  (numpy's argpartition); nothing is O(N*F). The search then reads K*(F+1) windows of 2W+1 values:
  O(K F W), whatever N. While N < K*(F+1) it is cheaper to store each vector's sliding-window
  maxima once (O(N)) and read one value per window; both paths read the same float32 maxima, so
  they give identical theta. The inner loop is compiled with numba (``_kernels.py``).
- At large N the K*(F+1) reads are scattered over F+1 vectors of N floats and become cache misses;
  ``benchmarks/sequence_overhead.py`` measures what that costs.
- Candidate sets (``candidates=M``; by default on maps of more than ``KEEP_WHOLE_UP_TO`` places):
  each stored frame is its M best places with its mean, std and floor (``..candidates``), so the
  state is (F+1) x M per technique and nothing per frame is O(N) on this side; a technique may hand
  over its candidates directly. A window holding a kept place reads its exact maximum, one holding
  none the fill (``FILL``). With every window holding a kept place the results are identical to
  whole vectors; ``benchmarks/sequence_candidates.py`` and ``sequence_candidates_large.py`` measure
  the difference otherwise.

Gap-filling decisions (not in the thesis; each is an option or a documented default):

- ``K`` is capped at N (K = 200, or N when smaller; ``docs/design.md``, "SIC and MuSIC").
- Frames are identified by a per-sequence clock, so a technique that did not run on some frames
  (A-MuSIC inactive techniques, failures) simply has those terms skipped.
- ``refine=True``: after choosing m, the match becomes the place with the best *current* similarity
  inside [m-W, m+W] (``docs/design.md``: with W = 3 theta is flat around the true place and the argmax
  wanders up to W places; refining recovers most of that). The ranked list starts with the refined
  match.
- ``directions="both"``: also score the backward trajectory (k+f instead of k-f) and keep, per
  candidate, the larger theta, for routes that can be driven in reverse. The thesis only searches
  forward (the default); a reversed traversal otherwise loses its sequence information.
- A constant vector (sigma = 0) is stored as zeros (no evidence). Its candidates then come from the
  technique's previous frame shifted one place forward (the sequential assumption), so SIC still
  produces a history-based match; with no previous frame the candidates are arbitrary and the
  output is flagged ``informative=False``.
- Calibrated scores for choosing between techniques (MuSIC): ``standing`` =
  (theta_m - mean) / std over the K candidates' theta, and ``margin`` = theta_m minus the best theta
  of a candidate more than 2W+2 places from m (if there is none, minus the smallest theta). See
  ``music.py``.
- The ranked list (top 10 by theta) is padded with the best remaining places by current similarity
  when K < 10, so Recall@10 is defined for any K.

The online, one-frame-at-a-time object with the common interface is :class:`SIC`: the engine
:class:`SICCore` (the theta search of :class:`SICBank`, the choice rules, the confidence and the
reliability flag) over a single technique. ``music.py``'s MuSIC is the same engine over several
techniques, so the two are interchangeable and share all edge-case handling; this module imports
nothing from ``music.py``.
"""
from __future__ import annotations

import functools

import threading
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..candidates import Candidates, check_candidates
from . import _kernels as _k
from .base import AGREE_FRAMES, AGREE_TOL, FrameResult, N_RANKED, check_state, clean_vector, pad_ranked
from .evidence import check_places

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


RULES = ("theta", "standing", "margin", "zmargin")
CONFIDENCES = ("theta", "score")
RELIABILITY_RULES = ("agree", "standing", "margin", "agree+standing", "none")

#: The default choice rule (MuSIC; for SIC it only names the ``confidence="score"`` value), chosen
#: on the tuning block with the clip, prediction, F = 80 and W = 1 above (``rule.json``: the larger
#: MuSIC R@1, then its standard AUC): theta 0.993, standing 0.991, margin 0.987, zmargin 0.984. On
#: unclipped vectors theta loses (a heavy-tailed technique such as SAD gets larger theta whatever its
#: accuracy); the clip takes those tails away.
DEFAULT_RULE = "theta"
#: The default confidence, chosen with the rule: MuSIC standard AUC 0.993 with "theta" (the thesis's
#: Eq. 5.2), 0.992 with "score".
DEFAULT_CONFIDENCE = "theta"
#: The default reliability flag: ``"agree"`` with ``base.AGREE_TOL`` / ``base.AGREE_FRAMES`` (the
#: measurements are there); the other rules are options.
DEFAULT_RELIABILITY_RULE = "agree"
DEFAULT_RELIABILITY_THRESHOLD = 2.0
DEFAULT_RELIABILITY: dict[str, Any] = {
    "reliable_rule": DEFAULT_RELIABILITY_RULE, "reliable_threshold": DEFAULT_RELIABILITY_THRESHOLD,
    "reliable_tol": AGREE_TOL, "reliable_frames": AGREE_FRAMES}
@dataclass
class Evaluation:
    """MuSIC's evaluation of one frame before it is wrapped in a FrameResult (used by A-MuSIC)."""

    frame: int
    technique: str
    match: int
    confidence: float
    ranked: tuple[int, ...]
    failed: tuple[str, ...]
    notes: tuple[str, ...]
    scores: dict[str, float] = field(default_factory=dict)
    theta_m: dict[str, float] = field(default_factory=dict)
    current: dict[str, float] = field(default_factory=dict)
    standing: float = 0.0
    margin: float = 0.0
    #: False: the frame carries no evidence (``evidence.py``): flagged by the caller, or its match is a
    #: void map place
    evidence: bool = True
    #: True: the frame was not stored (no evidence from the caller: the previous place held)
    held: bool = False


class SICCore:
    """SIC over one or more techniques with a choice among them: the engine of :class:`SIC` (one
    technique) and :class:`~service.vpr.sequence.music.MuSIC` (several), for a map of ``n_places``
    places; the rules are described in ``music.py``.

    Keywords: ``k``, ``f``, ``w`` (SIC), ``rule`` (see module doc), ``confidence``, ``refine``,
    ``directions`` (``sic.py``), and the reliability options ``reliable_rule``,
    ``reliable_threshold``, ``reliable_tol``, ``reliable_frames``.
    """

    kind = "sic_core"

    def __init__(self, techniques: Sequence[str], n_places: int, k: int = DEFAULT_K,
                 f: int = DEFAULT_F, w: int = DEFAULT_W, rule: str = DEFAULT_RULE,
                 confidence: str | None = None, refine: bool = False, directions: str = "forward",
                 reliable_rule: str = DEFAULT_RELIABILITY_RULE,
                 reliable_threshold: float = DEFAULT_RELIABILITY_THRESHOLD,
                 reliable_tol: int = AGREE_TOL,
                 reliable_frames: int = AGREE_FRAMES,
                 candidates: int | None = None, clip: str | None = None,
                 predict: bool | None = None, void: Any = None, repeats: Any = None,
                 hold: bool = DEFAULT_HOLD) -> None:
        techniques = tuple(str(t) for t in techniques)
        if not techniques:
            raise ValueError("MuSIC needs at least one technique")
        if len(set(techniques)) != len(techniques):
            raise ValueError(f"duplicate technique names in {list(techniques)}")
        if rule not in RULES:
            raise ValueError(f"unknown MuSIC rule {rule!r}; choose one of {RULES}")
        if confidence is None:
            confidence = DEFAULT_CONFIDENCE
        if confidence not in CONFIDENCES:
            raise ValueError(f"unknown confidence {confidence!r}; choose one of {CONFIDENCES}")
        if reliable_rule not in RELIABILITY_RULES:
            raise ValueError(f"unknown reliable_rule {reliable_rule!r}; choose one of {RELIABILITY_RULES}")
        if int(reliable_frames) < 1 or int(reliable_tol) < 0:
            raise ValueError("reliable_frames must be >= 1 and reliable_tol >= 0")
        self.techniques = techniques
        self.n_places = int(n_places)
        self.rule = rule
        self.confidence = confidence
        self.reliable_rule = reliable_rule
        self.reliable_threshold = float(reliable_threshold)
        self.reliable_tol = int(reliable_tol)
        self.reliable_frames = int(reliable_frames)
        self._index = {t: i for i, t in enumerate(techniques)}
        #: map places whose reference frame is blank (``evidence.void_places``): a match there carries
        #: no evidence; map places whose frame repeats the one before (``evidence.map_repeats``): one
        #: physical place with the one before. Map data, not parameters: not in ``params`` nor in the state.
        self.void = check_places(void, self.n_places, "void")
        self.repeats = check_places(repeats, self.n_places, "repeats")
        self.hold = bool(hold)
        self._candidates_asked = None if candidates is None else int(candidates)
        self._clip_asked = clip
        self._predict_asked = None if predict is None else bool(predict)
        self._bank = SICBank(n_places, len(techniques), k, f, w, refine, directions,
                             resolve_candidates(candidates, int(n_places)), DEFAULT_CLIP if clip is None else clip,
                             int(candidates) if candidates else DEFAULT_CANDIDATES,
                             DEFAULT_PREDICT if predict is None else bool(predict))
        self.reset()

    # -- configuration -----------------------------------------------------------------------
    @property
    def params(self) -> dict[str, Any]:
        b = self._bank
        out = {"k": b.k_requested, "f": b.F, "w": b.W, "rule": self.rule,
               "confidence": self.confidence, "refine": b.refine, "directions": b.directions,
               "reliable_rule": self.reliable_rule, "reliable_threshold": self.reliable_threshold,
               "reliable_tol": self.reliable_tol, "reliable_frames": self.reliable_frames}
        if self._candidates_asked is not None:  # absent by default, so states saved before it still load
            out["candidates"] = self._candidates_asked
        if self._clip_asked is not None:  # likewise
            out["clip"] = self._clip_asked
        if self._predict_asked is not None:
            out["predict"] = self._predict_asked
        if self.hold != DEFAULT_HOLD:  # absent by default, so states saved before it still load
            out["hold"] = self.hold
        return out

    @property
    def clip(self) -> str:
        """How stored frames are clipped (:data:`CLIPS`)."""
        return self._bank.clip

    @property
    def candidates(self) -> int:
        """Places this method keeps per frame and technique (0: whole vectors). When it is above 0,
        a technique may hand over :class:`~service.vpr.candidates.Candidates` of at least this
        many places instead of its whole vector (``Technique.score_candidates``)."""
        return self._bank.M

    @property
    def F(self) -> int:
        return self._bank.F

    @property
    def W(self) -> int:
        return self._bank.W

    def reset(self) -> None:
        self._bank.reset()
        self._frame = 0
        self._clock = 0  # SIC's history clock: frames with evidence only
        self._prev_match = -1
        self._agree_run = 0
        self._prev: tuple[str, float, tuple[int, ...]] = ("", float("-inf"), ())
        self._last_held: Evaluation | None = None

    # -- online interface --------------------------------------------------------------------
    def wanted(self) -> list[str]:
        return list(self.techniques)

    def step(self, vectors: Mapping[str, Any], evidence: bool = True) -> FrameResult:
        """One frame; ``evidence=False``: the caller knows the frame carries no evidence (a blank
        frame, a robot standing still: ``evidence.py``), so it holds the reliability flag."""
        ev = self.with_evidence(self.evaluate(vectors, self.techniques, evidence=evidence), evidence)
        return FrameResult(ev.match, ev.confidence, ev.technique, self.techniques, False,
                           self.techniques, self.judge(ev), ev.ranked, ev.failed, ev.frame,
                           ev.scores, ev.notes)

    # -- the algorithm -----------------------------------------------------------------------
    def evaluate(self, vectors: Mapping[str, Any], allowed: Sequence[str], history: int | None = None,
                 again: bool = False, evidence: bool = True) -> Evaluation:
        """Run SIC on the ``allowed`` techniques' vectors of this frame and choose one. ``history``:
        theta over at most this many frames; ``again``: the same frame as the previous call (the
        clock does not move; A-MuSIC's selection scores a frame on equal histories, then in full);
        ``evidence=False``: the frame carries no evidence (``evidence.py``); with ``hold`` it is not
        matched, see :meth:`_held`."""
        unknown = [name for name in vectors if name not in self._index]
        if unknown:
            raise ValueError(f"unknown technique(s) {unknown}; this method runs {list(self.techniques)}")
        frame = self._frame - 1 if again else self._frame
        if not again:
            self._frame += 1
        if not evidence and self.hold and self._prev_match >= 0:
            if not again or self._last_held is None:
                self._last_held = self._held(frame)
            return self._last_held
        self._last_held = None
        if again:
            t = self._clock - 1
        else:
            t = self._clock
            self._clock += 1
        failed: list[str] = []
        notes: list[str] = []
        present: list[int] = []
        rows: list[np.ndarray | Candidates] = []
        for name in allowed:
            if name not in vectors:
                failed.append(name)
                notes.append(f"{name} failed: no vector provided")
                continue
            v: np.ndarray | Candidates | None
            if isinstance(vectors[name], Candidates):
                v, note = check_candidates(name, vectors[name], self.n_places)
            else:
                v, note = clean_vector(name, vectors[name], self.n_places)
            if note:
                notes.append(note)
            if v is None:
                failed.append(name)
            else:
                present.append(self._index[name])
                rows.append(v)
        if not present:
            match = min(self._prev_match + 1, self.n_places - 1) if self._prev_match >= 0 else 0
            return Evaluation(frame, "", int(match), float("-inf"), pad_ranked([match]), tuple(failed),
                              tuple(notes))
        out = self._bank.observe(t, present, rows, history)
        n = np.maximum(out.n_frames, 1)
        if self.rule == "theta":
            score = out.theta_m / n
        elif self.rule == "standing":
            score = out.standing.astype(np.float64)
        elif self.rule == "margin":
            score = out.margin / n
        else:
            sd = out.theta_sd
            score = np.where(sd > 0, out.margin / np.where(sd > 0, sd, 1.0), 0.0)
        # prefer techniques with information this frame; ties go to the first listed
        tier = np.where(out.informative & ~out.degenerate, 2, np.where(out.informative, 1, 0))
        for i in np.flatnonzero(out.degenerate):
            notes.append(f"{self.techniques[present[i]]}: constant vector (no information this frame)")
        key = np.where(tier == tier.max(), score, -np.inf)
        c = int(np.argmax(key)) if np.isfinite(key).any() else int(np.argmax(tier))
        name = self.techniques[present[c]]
        names = [self.techniques[p] for p in present]
        conf = float(out.theta_m[c]) if self.confidence == "theta" else float(score[c])
        self._prev = (name, conf, tuple(int(r) for r in out.ranked[c]))
        return Evaluation(frame, name, int(out.match[c]), conf, pad_ranked(out.ranked[c]), tuple(failed),
                          tuple(notes), {nm: float(s) for nm, s in zip(names, score)},
                          {nm: float(s) for nm, s in zip(names, out.theta_m)},
                          {nm: float(s) for nm, s in zip(names, out.current)},
                          standing=float(out.standing[c]), margin=float(out.margin[c] / n[c]))

    def _held(self, frame: int) -> Evaluation:
        """A frame without evidence (a robot standing still, a blank frame): nothing is stored (SIC's
        history clock does not move, so the history stays consecutive places, Eq. 5.1) and the robot
        stays on its place: the previous match, or the place after it when the map's own traversal
        stood still from there (``repeats``: map place prev + 1 or prev + 2 repeats the one before it,
        one physical place, so the frame alignment moves on); then SIC's clock moves one frame with
        nothing stored (Eq. 5.1's terms of that frame are skipped), so the stored frames stay aligned
        with the map's places.
        The technique, confidence and ranking are the previous frame's."""
        prev = self._prev_match
        nxt = prev + 1
        match = prev
        if nxt < self.n_places and self.repeats is not None and self.repeats[nxt:nxt + 2].any():
            match = nxt
            self._bank.hold(self._clock, 1)
            self._clock += 1
        name, conf, ranked = self._prev
        return Evaluation(frame, name, int(match), conf, pad_ranked([match] + [r for r in ranked if r != match]),
                          (), ("no evidence on this frame: the previous place held",), evidence=False,
                          held=True)

    def with_evidence(self, ev: Evaluation, evidence: bool = True) -> Evaluation:
        """``ev`` marked as carrying no evidence when the caller says so or its match is a void place."""
        ev.evidence = bool(evidence) and not (self.void is not None and bool(self.void[ev.match]))
        return ev

    def judge(self, ev: Evaluation) -> bool:
        """The reliability flag of one evaluated frame (updates the agreement run).

        A frame with evidence agrees when its match is within ``reliable_tol`` of the previous match
        moved one place forward. A frame without (``ev.evidence`` False, ``evidence.py``) neither
        grows nor restarts the run when its match stays within ``reliable_tol`` of the previous match
        or of the place after it (a robot standing still, or creeping): the flag it had is held. A
        match that leaves that range restarts the run either way."""
        prev, tol, last = self._prev_match, self.reliable_tol, self.n_places - 1
        if not ev.evidence:
            stays = prev >= 0 and ev.technique != "" and prev - tol <= ev.match <= min(prev + 1, last) + tol
            self._agree_run = self._agree_run if stays else 0
        else:
            agrees = prev >= 0 and ev.technique != "" and abs(ev.match - min(prev + 1, last)) <= tol
            self._agree_run = self._agree_run + 1 if agrees else 0
        self._prev_match = ev.match
        if ev.technique == "":
            return False
        if self.reliable_rule == "none":
            return False
        agree_ok = self._agree_run >= self.reliable_frames
        if self.reliable_rule == "agree":
            return agree_ok
        if self.reliable_rule == "margin":
            return ev.margin >= self.reliable_threshold
        standing_ok = ev.standing >= self.reliable_threshold
        if self.reliable_rule == "standing":
            return standing_ok
        return agree_ok and standing_ok

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return self._state(copy=True)

    def state_view(self) -> dict[str, Any]:
        """:meth:`state_dict` without copying the ring buffers (``SICBank.state_arrays``): for a
        caller that holds this object still while it reads them (a session writing its new rows)."""
        return self._state(copy=False)

    def _state(self, copy: bool) -> dict[str, Any]:
        state = {"kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
                 "params": self.params, "frame": self._frame, "prev_match": self._prev_match,
                 "agree_run": self._agree_run, "clock": self._clock, "prev_technique": self._prev[0],
                 "prev_confidence": self._prev[1], "prev_ranked": list(self._prev[2])}
        state.update({f"sic_{k}": v for k, v in self._bank.state_arrays(copy).items()})
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        if dict(state.get("params", {})) != self.params:
            raise ValueError(f"state dict params {state.get('params')} != {self.params}")
        self._bank.load_state_arrays({k[4:]: v for k, v in state.items() if k.startswith("sic_")})
        self._frame = int(state["frame"])
        self._prev_match = int(state["prev_match"])
        self._agree_run = int(state["agree_run"])
        # states saved before frames without evidence: every frame was stored
        self._clock = int(state.get("clock", self._frame))
        self._prev = (str(state.get("prev_technique", "")), float(state.get("prev_confidence", float("-inf"))),
                      tuple(int(r) for r in state.get("prev_ranked", ())))




class SIC(SICCore):
    """Online SIC over one technique: the engine of MuSIC with a single technique (same interface
    and results). ``SIC("hog", n_places)``; every keyword of :class:`SICCore` applies. With one
    technique there is nothing to choose: ``rule`` only defines the score that
    ``confidence="score"`` reports."""

    kind = "sic"

    def __init__(self, technique: str, n_places: int, **kwargs: Any) -> None:
        super().__init__([technique], n_places, **kwargs)
