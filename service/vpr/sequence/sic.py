"""SIC: Sequential Information Consistency (thesis ch. 5.1.1, Eq. 5.1, 5.2 and 5.3).

For the current frame q of one technique, with similarity vectors z-scored on their own (Eq. 5.3,
``S_hat = (S - mu) / sigma`` over the vector), and for each of the K best candidates k of ``S_q``::

    theta_k = sum_{f=0..F} max(S_hat_{q-f}[k-f-W .. k-f+W])           (Eq. 5.1)
    m = argmax_k theta_k,   confidence = theta_m                        (Eq. 5.2)

The window is inclusive and clipped to [0, N-1]; a term whose window is empty (k-f+W < 0), or whose
frame is older than the history or was not scored by this technique, is skipped (adds 0).

Implementation (cost independent of N for fixed K, thesis Fig. 5.5):

- When a vector arrives it is z-scored and its sliding-window maximum (width 2W+1, clipped) is
  stored once in a ring buffer of F+1 rows. The window maximum commutes with the positive affine
  z-scoring, so it is taken on the raw vector. This is O(N) per frame, like the z-scoring and the
  top-K the thesis needs anyway; nothing is O(N*F).
- theta for the K candidates is then one gather of K*(F+1) stored window maxima and a sum: the
  search is O(K*F), whatever N. Rows are padded with F zeros on both sides and a permanently zero
  row stands for missing frames, so "skipped" terms need no branches (they gather a 0).
- One :class:`SICBank` holds the rings of several techniques and evaluates them in one vectorised
  pass (MuSIC runs SIC on every technique each frame).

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
from scipy.ndimage import maximum_filter1d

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


class SICBank:
    """Ring buffers and the vectorised theta search for ``n_techniques`` techniques over N places."""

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
        # row layout: [F zeros][N + 2W window maxima, extended index e = j + W][F zeros]
        self._row = self.n_places + 2 * self.W + 2 * self.F
        self._fs = np.arange(self.F + 1, dtype=np.int64)
        self.reset()

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        T, F = self.n_techniques, self.F
        # slot F+1 of every technique stays zero: missing frames gather from it
        self.hist = np.zeros((T, F + 2, self._row), dtype=np.float32)
        self.frame_of = np.full((T, F + 1), -1, dtype=np.int64)

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {"hist": self.hist.copy(), "frame_of": self.frame_of.copy()}

    def load_state_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        hist = np.asarray(arrays["hist"], dtype=np.float32)
        frame_of = np.asarray(arrays["frame_of"], dtype=np.int64)
        if hist.shape != self.hist.shape or frame_of.shape != self.frame_of.shape:
            raise ValueError(f"SIC state shapes {hist.shape}/{frame_of.shape} do not match "
                             f"{self.hist.shape}/{self.frame_of.shape} (different N, F or W?)")
        self.hist = hist.copy()
        self.frame_of = frame_of.copy()

    # -- one frame ---------------------------------------------------------------------------
    def observe(self, t: int, present: Sequence[int], vectors: np.ndarray) -> SICFrame:
        """Store the frame-``t`` vectors of the techniques ``present`` and run Eq. 5.1 / 5.2.

        ``vectors``: (P, N) finite float array, row i for technique ``present[i]``. Frames must be
        observed in increasing ``t``; a technique may skip frames.
        """
        N, K, F, W = self.n_places, self.K, self.F, self.W
        present = np.asarray(present, dtype=np.int64)
        V = np.asarray(vectors, dtype=np.float64).reshape(len(present), N)
        P = len(present)
        slot = t % (F + 1)

        # Eq. 5.3 z-scoring, applied to the window maxima (max commutes with a positive affine map)
        mu = V.mean(axis=1)
        sd = V.std(axis=1)
        scale = np.maximum(np.abs(V).max(axis=1), 1e-300)
        degenerate = ~(sd > 1e-12 * scale)
        if W > 0:
            padded = np.full((P, N + 2 * W), -np.inf)
            padded[:, W:W + N] = V
            wmax = maximum_filter1d(padded, size=2 * W + 1, axis=1, mode="nearest")
        else:
            wmax = V
        safe_sd = np.where(degenerate, 1.0, sd)
        rows = (wmax - mu[:, None]) / safe_sd[:, None]
        rows[degenerate] = 0.0
        self.hist[present, slot, F:F + N + 2 * W] = rows
        self.frame_of[present, slot] = t

        # the K candidates of the current vector
        if K < N:
            cand = np.argpartition(-V, K - 1, axis=1)[:, :K]
        else:
            cand = np.broadcast_to(np.arange(N), (P, N)).copy()
        informative = np.ones(P, dtype=bool)
        if degenerate.any():
            prev_slot = (t - 1) % (F + 1)
            for i in np.flatnonzero(degenerate):
                p = present[i]
                if t >= 1 and self.frame_of[p, prev_slot] == t - 1 and self.hist[p, prev_slot].any():
                    # the previous frame's window maxima, shifted one place forward
                    prev = self.hist[p, prev_slot, F + W:F + W + N]
                    shifted = np.concatenate(([-np.inf], prev[:-1])) if N > 1 else prev
                    cand[i] = np.argpartition(-shifted, K - 1)[:K] if K < N else np.arange(N)
                else:
                    informative[i] = False

        # Eq. 5.1: one gather of K * (F+1) window maxima per technique and direction
        t_f = t - self._fs
        slots = t_f % (F + 1)
        valid = (self.frame_of[present][:, slots] == t_f[None, :]) & (t_f >= 0)[None, :]
        slot_idx = np.where(valid, slots[None, :], F + 1)
        base = (present[:, None] * (F + 2) + slot_idx) * self._row + (F + W)
        flat = self.hist.reshape(-1)
        theta = np.take(flat, cand[:, :, None] + (base - self._fs)[:, None, :]).sum(axis=2, dtype=np.float64)
        if self.directions == "both":
            back = np.take(flat, cand[:, :, None] + (base + self._fs)[:, None, :]).sum(axis=2, dtype=np.float64)
            theta = np.maximum(theta, back)
        n_frames = valid.sum(axis=1)

        # Eq. 5.2 and the ranked list
        rows_i = np.arange(P)
        n_rank = min(N_RANKED, K)
        if n_rank < K:
            top = np.argpartition(-theta, n_rank - 1, axis=1)[:, :n_rank]
        else:
            top = np.broadcast_to(np.arange(K), (P, K)).copy()
        top = np.take_along_axis(top, np.argsort(-np.take_along_axis(theta, top, axis=1), axis=1,
                                                 kind="stable"), axis=1)
        ranked = np.take_along_axis(cand, top, axis=1)
        best = ranked[:, 0]                      # m = argmax theta (Eq. 5.2)
        theta_m = theta[rows_i, top[:, 0]]

        # calibrated scores (music.py)
        sd_t = theta.std(axis=1)
        standing = np.where(sd_t > 0, (theta_m - theta.mean(axis=1)) / np.where(sd_t > 0, sd_t, 1.0), 0.0)
        far = np.abs(cand - best[:, None]) > 2 * W + 2
        far_best = np.where(far, theta, -np.inf).max(axis=1)
        far_best = np.where(np.isfinite(far_best), far_best, theta.min(axis=1))
        margin = theta_m - far_best

        match = best.copy()
        if self.refine and W > 0:
            win = best[:, None] + np.arange(-W, W + 1)[None, :]
            ok = (win >= 0) & (win < N)
            vals = np.where(ok, np.take_along_axis(V, np.clip(win, 0, N - 1), axis=1), -np.inf)
            match = win[rows_i, np.argmax(vals, axis=1)]
            match = np.where(degenerate, best, match)  # a constant vector has nothing to refine on
        if K < N_RANKED or self.refine:
            ranked = self._finish_ranked(ranked, match, V, degenerate)
        return SICFrame(present, match.astype(np.int64), theta_m, n_frames, standing, margin,
                        ranked, informative, degenerate, sd_t)

    def _finish_ranked(self, ranked: np.ndarray, match: np.ndarray, V: np.ndarray,
                       degenerate: np.ndarray) -> np.ndarray:
        """Refined match first; pad to 10 with the best current similarities when K < 10."""
        n_out = min(N_RANKED, self.n_places)
        out = np.full((len(match), n_out), -1, dtype=np.int64)
        for i in range(len(match)):
            seq = [int(match[i])] + [int(c) for c in ranked[i] if c != match[i]]
            if len(seq) < n_out and not degenerate[i]:
                extra = np.argpartition(-V[i], n_out - 1)[:n_out] if n_out < self.n_places else np.arange(self.n_places)
                extra = extra[np.argsort(-V[i][extra], kind="stable")]
                seen = set(seq)
                seq += [int(c) for c in extra if c not in seen]
            out[i, :min(len(seq), n_out)] = seq[:n_out]
        return out


class SIC:
    """Online SIC over one technique: MuSIC with a single technique (same interface and results).

    ``SIC("hog", n_places, k=200, f=20, w=1)``; see :class:`~service.vpr.sequence.music.MuSIC` for
    every keyword (``refine``, ``directions``, ``confidence``, reliability options).
    """

    kind = "sic"

    def __init__(self, technique: str, n_places: int, **kwargs: Any) -> None:
        from .music import MuSIC  # music.py builds on this module

        kwargs.pop("rule", None)  # one technique: nothing to choose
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
