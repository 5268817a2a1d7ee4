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

Gap-filling decisions (not in the thesis; each is an option or a documented default):

- ``K`` is capped at N (ALGORITHMS.md: "K = 200, or N when smaller").
- Frames are identified by a per-sequence clock, so a technique that did not run on some frames
  (A-MuSIC inactive techniques, failures) simply has those terms skipped.
- ``refine=True``: after choosing m, the match becomes the place with the best *current* similarity
  inside [m-W, m+W] (ALGORITHMS.md: with W = 3 theta is flat around the true place and the argmax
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

The online, one-frame-at-a-time object with the common interface is :class:`SIC`, which is MuSIC
over a single technique (so the two are interchangeable and share all edge-case handling).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from . import _kernels as _k
from .base import N_RANKED

#: thesis defaults for SIC / MuSIC (ch. 5.2.3); A-MuSIC's Table 5.2 uses F = 25, W = 3
DEFAULT_K = 200
DEFAULT_F = 20
DEFAULT_W = 1
DIRECTIONS = ("forward", "both")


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
                 w: int = DEFAULT_W, refine: bool = False, directions: str = "forward") -> None:
        if n_places < 1:
            raise ValueError("n_places must be >= 1")
        if n_techniques < 1:
            raise ValueError("need at least one technique")
        if int(k) < 1 or int(f) < 0 or int(w) < 0:
            raise ValueError(f"SIC needs K >= 1, F >= 0, W >= 0 (got K={k}, F={f}, W={w})")
        if directions not in DIRECTIONS:
            raise ValueError(f"directions must be one of {DIRECTIONS}, got {directions!r}")
        self.n_places = int(n_places)
        self.n_techniques = int(n_techniques)
        self.k_requested = int(k)
        self.K = min(int(k), self.n_places)
        self.F = int(f)
        self.W = int(w)
        self.refine = bool(refine)
        self.directions = directions
        n_dir = 2 if directions == "both" else 1
        #: precompute window maxima per stored vector (O(N (2W+1))) only when that is cheaper than
        #: taking them per candidate (O(K (F+1) (2W+1) directions))
        self.use_wmax = self.W > 0 and self.n_places < self.K * (self.F + 1) * n_dir
        self.reset()

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        T, F1, N, W = self.n_techniques, self.F + 1, self.n_places, self.W
        self.raw = np.zeros((T, F1, N), dtype=np.float32)
        self.wmax = np.zeros((T, F1, N + 2 * W) if self.use_wmax else (1, 1, 1), dtype=np.float32)
        self.mu = np.zeros((T, F1), dtype=np.float64)
        self.sd = np.zeros((T, F1), dtype=np.float64)   # 0 = constant vector (contributes nothing)
        self.frame_of = np.full((T, F1), -1, dtype=np.int64)
        # per-frame scratch and outputs (not state)
        self._cand = np.empty(self.K, dtype=np.int64)
        self._theta = np.empty(self.K)
        self._stats = np.empty((T, 7))
        self._ranked = np.empty((T, min(N_RANKED, self.K)), dtype=np.int64)
        self._flags = np.empty(T, dtype=np.int64)

    _STATE = ("raw", "wmax", "mu", "sd", "frame_of")

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in self._STATE}

    def load_state_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        missing = [name for name in self._STATE if name not in arrays]
        if missing:
            raise ValueError(f"SIC state is missing {missing}")
        for name in self._STATE:
            cur = getattr(self, name)
            new = np.asarray(arrays[name], dtype=cur.dtype)
            if new.shape != cur.shape:
                raise ValueError(f"SIC state {name} has shape {new.shape}, expected {cur.shape} "
                                 "(different N, K, F, W or directions?)")
        for name in self._STATE:
            setattr(self, name, np.array(arrays[name], dtype=getattr(self, name).dtype))

    # -- one frame ---------------------------------------------------------------------------
    def observe(self, t: int, present: Sequence[int], vectors: Sequence[np.ndarray]) -> SICFrame:
        """Store the frame-``t`` vectors of the techniques ``present`` and run Eq. 5.1 / 5.2.

        ``vectors[i]``: finite float32/float64 vector of length N for technique ``present[i]``.
        Frames must come in increasing ``t``; a technique may skip frames.
        """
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
                cand[:] = np.sort(_k.top_k_indices(v, K))
            flags[i] = _k.sic_frame(v, int(present[i]), int(t), K, self.F, self.W, both, self.refine,
                                    self.use_wmax, raw, wmax, mu, sd, frame_of, cand, theta,
                                    ranked[i], stats[i])
        degenerate = flags >= 1
        match = stats[:, 0].astype(np.int64)
        if K < N_RANKED or self.refine:
            ranked = self._finish_ranked(ranked, match, vectors, degenerate)
        else:
            ranked = ranked.copy()
        return SICFrame(np.asarray(present, dtype=np.int64), match, stats[:, 1].copy(),
                        stats[:, 2].astype(np.int64), stats[:, 3].copy(), stats[:, 4].copy(),
                        ranked, flags != 2, degenerate, stats[:, 5].copy(), stats[:, 6].copy())

    def _finish_ranked(self, ranked: np.ndarray, match: np.ndarray, vectors,
                       degenerate: np.ndarray) -> np.ndarray:
        """Refined match first; pad to 10 with the best current similarities when K < 10."""
        n_out = min(N_RANKED, self.n_places)
        out = np.full((len(match), n_out), -1, dtype=np.int64)
        for i in range(len(match)):
            seq = [int(match[i])] + [int(c) for c in ranked[i] if c != match[i]]
            if len(seq) < n_out and not degenerate[i]:
                v = np.asarray(vectors[i])
                extra = np.argsort(-v, kind="stable")[:n_out + len(seq)]
                seen = set(seq)
                seq += [int(c) for c in extra if c not in seen]
            out[i, :min(len(seq), n_out)] = seq[:n_out]
        return out


class SIC:
    """Online SIC over one technique: MuSIC with a single technique (same interface and results).

    ``SIC("hog", n_places, k=200, f=20, w=1)``; see :class:`~service.vpr.sequence.music.MuSIC` for
    every keyword (``refine``, ``directions``, ``confidence``, reliability options). With one
    technique there is nothing to choose: ``rule`` only defines the score that
    ``confidence="score"`` reports.
    """

    kind = "sic"

    def __init__(self, technique: str, n_places: int, **kwargs: Any) -> None:
        from .music import MuSIC  # music.py builds on this module

        self._m = MuSIC([technique], n_places, **kwargs)
        self._m.kind = self.kind

    @property
    def techniques(self) -> tuple[str, ...]:
        return self._m.techniques

    @property
    def n_places(self) -> int:
        return self._m.n_places

    @property
    def params(self) -> dict[str, Any]:
        return self._m.params

    def wanted(self) -> list[str]:
        return self._m.wanted()

    def step(self, vectors: Mapping[str, Any]):
        return self._m.step(vectors)

    def reset(self) -> None:
        self._m.reset()

    def state_dict(self) -> dict[str, Any]:
        return self._m.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._m.load_state_dict(state)
