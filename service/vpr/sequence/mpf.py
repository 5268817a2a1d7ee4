"""MPF: Multi-Process Fusion, online (Hausler, Jacobson & Milford, RA-L 2019).

The thesis's main multi-technique competitor (ch. 5.3.2, Table 5.4): every technique runs on every
frame, their normalised distances are fused, and a hidden Markov model over the places, decoded with
Viterbi over the last ``seq_len = 20`` frames, gives the match.

- Observations: per technique, the distance ``d = max(s) - s`` of a similarity vector s is
  normalised to [0, 1] over the places, ``(d - min d) / (max d - min d)``; the frame's cost is the
  mean over the techniques that produced a vector. (MPF normalises each method's difference vector
  so no method dominates by scale; summing is the same as the mean up to a constant.)
- Transitions: from place i to i + 0 .. i + ``max_jump`` (= 5), uniform, nothing else allowed.
- Decoding: with uniform allowed transitions and emission log-likelihoods linear in the cost, the
  Viterbi recursion is the min-sum ``V_f[n] = c_f[n] + min_{j=0..5} V_{f-1}[n - j]`` over the last
  20 frames (recomputed each frame, as a sliding-window decoder must); the match is ``argmin V``.
  O(N * seq_len * max_jump) per frame.

Decisions (not fixed by the MPF paper as used by the thesis):

- Confidence = (second-best end cost outside +-``match_window`` places of the match minus the best)
  divided by the number of frames decoded: a per-frame cost margin, higher = more confident.
- A constant vector gives an all-zero (no information) cost row for that technique; a failed
  technique is left out of the mean; if all fail, the frame's cost row is zero (the HMM still moves).
- Paths may start anywhere on the first decoded frame (uniform prior); the first frames of a
  sequence use the frames available.
- ``FrameResult.technique`` names the fused techniques ("a+b+c"); ``reliable`` is the
  sequence-agreement flag of ``base.SequenceAgreement``.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from .base import (FrameResult, N_RANKED, SequenceAgreement, check_state, clean_vector, pad_ranked,
                   top_indices)

DEFAULT_SEQ_LEN = 20
DEFAULT_MAX_JUMP = 5
DEFAULT_MATCH_WINDOW = 5


class MPF:
    """Online MPF over ``techniques`` (``mpf(t1, t2, ...)`` in a method spec)."""

    kind = "mpf"

    def __init__(self, techniques: Sequence[str], n_places: int, seq_len: int = DEFAULT_SEQ_LEN,
                 max_jump: int = DEFAULT_MAX_JUMP, match_window: int = DEFAULT_MATCH_WINDOW) -> None:
        techniques = tuple(str(t) for t in techniques)
        if not techniques or len(set(techniques)) != len(techniques):
            raise ValueError(f"MPF needs distinct technique names, got {list(techniques)}")
        if n_places < 1:
            raise ValueError("n_places must be >= 1")
        if int(seq_len) < 1 or int(max_jump) < 0 or int(match_window) < 0:
            raise ValueError("need seq_len >= 1, max_jump >= 0, match_window >= 0")
        self.techniques = techniques
        self.n_places = int(n_places)
        self.seq_len = int(seq_len)
        self.max_jump = int(max_jump)
        self.match_window = int(match_window)
        self.reset()

    @property
    def params(self) -> dict[str, Any]:
        return {"seq_len": self.seq_len, "max_jump": self.max_jump, "match_window": self.match_window}

    def reset(self) -> None:
        self._costs = np.zeros((self.seq_len, self.n_places), dtype=np.float64)
        self._frame = 0
        self._agree = SequenceAgreement(self.n_places)

    def wanted(self) -> list[str]:
        return list(self.techniques)

    def step(self, vectors: Mapping[str, Any]) -> FrameResult:
        unknown = [k for k in vectors if k not in self.techniques]
        if unknown:
            raise ValueError(f"unknown technique(s) {unknown}; this method runs {list(self.techniques)}")
        t = self._frame
        self._frame += 1
        N = self.n_places
        cost = np.zeros(N)
        used = 0
        failed, notes = [], []
        for name in self.techniques:
            v, note = clean_vector(name, vectors.get(name), N)
            if note:
                notes.append(note)
            if v is None:
                failed.append(name)
                continue
            lo, hi = v.min(), v.max()
            if hi > lo:
                cost += (hi - v) / (hi - lo)
            else:
                notes.append(f"{name}: constant vector (no information this frame)")
            used += 1
        if used:
            cost /= used
        self._costs[t % self.seq_len] = cost
        n_dec = min(t + 1, self.seq_len)
        V = self._costs[(t - n_dec + 1) % self.seq_len].copy()
        for f in range(t - n_dec + 2, t + 1):
            prev = V
            best = prev.copy()
            for j in range(1, min(self.max_jump, N - 1) + 1):
                np.minimum(best[j:], prev[:-j], out=best[j:])
            V = best + self._costs[f % self.seq_len]
        ranked = top_indices(-V, N_RANKED)
        m = int(ranked[0])
        w = self.match_window
        outside = np.ones(N, dtype=bool)
        outside[max(0, m - w):m + w + 1] = False
        second = float(V[outside].min()) if outside.any() else float(V[m])
        conf = (second - float(V[m])) / n_dec
        if not used:
            conf = float("-inf")
        reliable = self._agree.update(m, valid=bool(used))
        return FrameResult(m, conf, "+".join(n for n in self.techniques if n not in failed) if used else "",
                           self.techniques, False, self.techniques, reliable, pad_ranked(ranked),
                           tuple(failed), t, {}, tuple(notes))

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
                "params": self.params, "frame": self._frame, "costs": self._costs.copy(),
                **self._agree.state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        if dict(state.get("params", {})) != self.params:
            raise ValueError(f"state dict params {state.get('params')} != {self.params}")
        costs = np.asarray(state["costs"], dtype=np.float64)
        if costs.shape != self._costs.shape:
            raise ValueError(f"state dict cost history shape {costs.shape} != {self._costs.shape}")
        self._costs = costs.copy()
        self._frame = int(state["frame"])
        self._agree.load(state)
