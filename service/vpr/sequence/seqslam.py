"""SeqSLAM's sequence search, online (Milford & Wyeth, ICRA 2012; OpenSeqSLAM2 defaults).

Baseline for SIC (thesis ch. 5.3.1, Table 5.3, Fig. 5.5). One technique's per-frame vectors go in
(the CLI feeds SAD, SeqSLAM's own front end, but any technique works):

1. Difference: ``d = max(s) - s`` for a similarity vector s (higher = more similar), so d >= 0 and 0
   at the best place; the contrast enhancement below makes the choice between ``-s`` and
   ``max(s) - s`` irrelevant (it removes any per-frame offset).
2. Contrast enhancement along the reference axis (OpenSeqSLAM ``R = 10``): for each place i,
   ``(d_i - mean(d[a..b])) / std(d[a..b])`` over ``a = max(0, i - R/2)``, ``b = min(N-1, i + R/2)``
   (MATLAB's sample std, N-1). Computed with cumulative sums: O(N).
3. Sequence search over ``ds = 10`` frames, velocities 0.8 .. 1.2 in steps of 0.1: the trajectory
   ending at place n on the current frame visits place ``n - floor(v * j)`` j frames ago; its score
   is the mean enhanced difference along it, the place score the minimum over velocities, the match
   the place of minimum score. O(N * ds * velocities) per frame, i.e. growing with N (Fig. 5.5).
4. Confidence: OpenSeqSLAM's uniqueness ratio ``r = best / second best outside +-R_window/2``
   (``R_window = 10``), reported as ``1 - r`` so that higher = more confident.

Decisions for the online setting (OpenSeqSLAM searches offline, with future frames):

- Only past frames are used: the trajectory *ends* at the current frame (``docs/design.md``, "SeqSLAM and MPF").
- Each enhanced column is shifted so its minimum is 0 (OpenSeqSLAM shifts the whole matrix by its
  global minimum, which an online method cannot know); the shift adds the same constant to every
  full trajectory, so the argmin is unchanged and the uniqueness ratio stays in [0, 1].
- Frames before the sequence start, or on which the technique failed, are left out of every
  trajectory alike (the score is the mean over the frames present). A trajectory that leaves the map
  (n - floor(v j) < 0) gets, for that frame, the frame's mean enhanced difference -- a neutral value
  -- instead of OpenSeqSLAM's infinite penalty, so the first places of the map can still be matched.
  (Averaging over the in-map terms only pulls matches to the first places of the map on synthetic
  routes: their shorter trajectories have more extreme means.)
- ``ds`` counts the frames of the trajectory including the current one.
- ``reliable`` is the sequence-agreement flag of ``base.SequenceAgreement`` (SeqSLAM has no other).
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .base import (FrameResult, N_RANKED, SequenceAgreement, check_state, clean_vector, only_technique, pad_ranked,
                   top_indices)

DEFAULT_DS = 10
DEFAULT_VMIN = 0.8
DEFAULT_VMAX = 1.2
DEFAULT_VSTEP = 0.1
DEFAULT_ENHANCE_WINDOW = 10
DEFAULT_MATCH_WINDOW = 10


def contrast_enhance(d: np.ndarray, window: int = DEFAULT_ENHANCE_WINDOW) -> np.ndarray:
    """Local z-score of ``d`` over ``[i - window//2, i + window//2]`` (clipped), sample std."""
    n = d.shape[-1]
    half = window // 2
    c1 = np.concatenate(([0.0], np.cumsum(d)))
    c2 = np.concatenate(([0.0], np.cumsum(d * d)))
    i = np.arange(n)
    a = np.maximum(i - half, 0)
    b = np.minimum(i + half, n - 1) + 1
    cnt = (b - a).astype(np.float64)
    mean = (c1[b] - c1[a]) / cnt
    var = np.maximum((c2[b] - c2[a]) - cnt * mean * mean, 0.0) / np.maximum(cnt - 1.0, 1.0)
    sd = np.sqrt(var)
    scale = max(float(np.abs(d).max()), 1e-300)
    ok = sd > 1e-12 * scale
    return np.where(ok, (d - mean) / np.where(ok, sd, 1.0), 0.0)


class SeqSLAM:
    """Online SeqSLAM over one technique (``seqslam(t)`` in a method spec)."""

    kind = "seqslam"

    def __init__(self, technique: str, n_places: int, ds: int = DEFAULT_DS,
                 vmin: float = DEFAULT_VMIN, vmax: float = DEFAULT_VMAX, vstep: float = DEFAULT_VSTEP,
                 enhance_window: int = DEFAULT_ENHANCE_WINDOW,
                 match_window: int = DEFAULT_MATCH_WINDOW) -> None:
        if n_places < 1:
            raise ValueError("n_places must be >= 1")
        if int(ds) < 1:
            raise ValueError(f"ds must be >= 1, got {ds}")
        if not (0 < vmin <= vmax and vstep > 0):
            raise ValueError(f"need 0 < vmin <= vmax and vstep > 0 (got {vmin}, {vmax}, {vstep})")
        if int(enhance_window) < 1 or int(match_window) < 0:
            raise ValueError("enhance_window must be >= 1 and match_window >= 0")
        self.techniques = (str(technique),)
        self.n_places = int(n_places)
        self.ds = int(ds)
        self.vmin, self.vmax, self.vstep = float(vmin), float(vmax), float(vstep)
        self.enhance_window = int(enhance_window)
        self.match_window = int(match_window)
        n_v = int(round((self.vmax - self.vmin) / self.vstep)) + 1
        self.velocities = self.vmin + self.vstep * np.arange(n_v)
        j = np.arange(self.ds)
        # offsets[v, j]: how many places back the trajectory was j frames ago
        self._offsets = np.floor(self.velocities[:, None] * j[None, :] + 1e-9).astype(np.int64)
        self.reset()

    @property
    def params(self) -> dict[str, Any]:
        return {"ds": self.ds, "vmin": self.vmin, "vmax": self.vmax, "vstep": self.vstep,
                "enhance_window": self.enhance_window, "match_window": self.match_window}

    def reset(self) -> None:
        self._hist = np.zeros((self.ds, self.n_places), dtype=np.float64)
        self._frame_of = np.full(self.ds, -1, dtype=np.int64)
        self._frame = 0
        self._agree = SequenceAgreement(self.n_places)

    def wanted(self) -> list[str]:
        return list(self.techniques)

    def step(self, vectors: Mapping[str, Any]) -> FrameResult:
        name = only_technique(self.techniques, vectors)
        t = self._frame
        self._frame += 1
        v, note = clean_vector(name, vectors.get(name), self.n_places)
        notes = (note,) if note else ()
        if v is None:
            self._agree.update(0, valid=False)
            return FrameResult(0, float("-inf"), "", self.techniques, False, self.techniques, False,
                               pad_ranked([]), (name,), t, {}, notes)
        dd = contrast_enhance(v.max() - v, self.enhance_window)
        dd -= dd.min()
        slot = t % self.ds
        self._hist[slot] = dd
        self._frame_of[slot] = t
        score = self._search(t)
        ranked = top_indices(-score, N_RANKED)
        m = int(ranked[0])
        half = self.match_window // 2
        outside = np.ones(self.n_places, dtype=bool)
        outside[max(0, m - half):m + half + 1] = False
        best = float(score[m])
        second = float(score[outside].min()) if outside.any() else best
        conf = 1.0 - best / second if second > 0 else 0.0
        return FrameResult(m, conf, name, self.techniques, False, self.techniques, self._agree.update(m),
                           pad_ranked(ranked), (), t, {name: conf}, notes)

    def _search(self, t: int) -> np.ndarray:
        N = self.n_places
        frames = t - np.arange(self.ds)
        valid = np.flatnonzero((frames >= 0) & (self._frame_of[frames % self.ds] == frames))
        rows = [self._hist[frames[j] % self.ds] for j in valid]
        means = [float(r.mean()) for r in rows]
        base = float(sum(means))
        best = np.full(N, np.inf)
        acc = np.empty(N)
        for offs in self._offsets:
            # a term that falls off the start of the map counts as the frame's mean value
            acc.fill(base)
            for j, row, mean in zip(valid, rows, means):
                o = int(offs[j])
                if o >= N:
                    continue
                acc[o:] += row[:N - o]
                acc[o:] -= mean
            np.minimum(best, acc, out=best)
        return best / len(valid)

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
                "params": self.params, "frame": self._frame, "hist": self._hist.copy(),
                "frame_of": self._frame_of.copy(), **self._agree.state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        if dict(state.get("params", {})) != self.params:
            raise ValueError(f"state dict params {state.get('params')} != {self.params}")
        hist = np.asarray(state["hist"], dtype=np.float64)
        if hist.shape != self._hist.shape:
            raise ValueError(f"state dict history shape {hist.shape} != {self._hist.shape}")
        self._hist = hist.copy()
        self._frame_of = np.asarray(state["frame_of"], dtype=np.int64).copy()
        self._frame = int(state["frame"])
        self._agree.load(state)
