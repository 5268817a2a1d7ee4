"""MuSIC: Multi-technique SIC (thesis ch. 5.1.2, Fig. 5.3).

Every frame, SIC (``sic.py``, Eq. 5.1-5.3) runs on every technique's own z-scored vectors; one
technique is chosen, and its SIC match m is the match.

Choice rules (``rule=``):

- ``"theta"`` -- the thesis: the technique with the largest z-scored theta_m.
- ``"standing"`` -- theta_m's standing among the technique's own K candidates,
  (theta_m - mean(theta)) / std(theta).
- ``"margin"`` -- theta_m minus the best theta of a candidate more than 2W+2 places from m.
- ``"zmargin"`` (ours) -- that margin divided by the std of theta over the K candidates: the margin
  in the technique's own units, scale-free like ``standing`` but blind to the place's neighbours.

Why calibrate: theta sums z-scores, and a technique whose z-scored vectors are heavier-tailed gets
larger theta whatever its accuracy. ALGORITHMS.md measured on Nordland dev (HOG + SAD) that the
thesis rule picks SAD on all 1000 frames (MuSIC R@1 0.83, below HOG+SIC's 0.93) while "standing"
(0.945) and "margin" (0.944) beat the best single technique. We reproduce the failure (SAD on
1000/1000 frames, R@1 0.842) but not the size of the fix at F = 20: standing 0.901, margin 0.918,
both below HOG+SIC's 0.927; zmargin 0.941 is above it (at F = 25 all three are above HOG+SIC's
0.957: 0.952 / 0.966 / 0.973). Our SAD (the service's, R@1 0.118 single frame) is weaker than the
0.22 ALGORITHMS.md quotes. The default is recorded at ``DEFAULT_RULE`` below.

Gap-filling decisions:

- Scores are compared per history frame: ``theta`` and ``margin`` are divided by the number of
  history frames that contributed (``n_frames``). When all techniques ran on all recent frames (plain
  MuSIC) this changes nothing; when some did not (A-MuSIC re-selection after a technique was
  inactive, or a technique that failed), it stops a technique with a fresh history from losing only
  because its sum has fewer terms.
- A technique whose current vector is constant is chosen only if no other technique has information;
  a failed technique (None, an exception, wrong shape, all NaN) is skipped and listed in ``failed``.
  If every technique fails the result has ``confidence = -inf``, ``technique = ""`` and, as the match,
  the previous match moved one place forward (the sequential assumption), or 0 on the first frame.
- ``confidence="theta"`` reports the chosen technique's raw theta_m (thesis, Eq. 5.2);
  ``confidence="score"`` reports the choice score instead (the default, see ``DEFAULT_CONFIDENCE``).
- Ties between techniques go to the one listed first.

Reliability flag (thesis ch. 6.2.3, future work: an online signal of whether a match is right).
``FrameResult.reliable`` is True when the rule ``reliable_rule`` holds:

- ``"agree"``: the match is within ``reliable_tol`` places of the previous frame's match moved one
  place forward (the sequence-predicted place), for the last ``reliable_frames`` frames in a row;
- ``"standing"`` / ``"margin"``: the chosen technique's standing / per-frame margin is at least
  ``reliable_threshold``;
- ``"agree+standing"``: both ``"agree"`` and ``"standing"``;
- ``"none"``: never reliable.

The defaults (``DEFAULT_RELIABILITY``) and their measured precision are recorded below.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .base import FrameResult, N_RANKED, check_state, clean_vector, pad_ranked
from .sic import DEFAULT_F, DEFAULT_K, DEFAULT_W, SICBank

RULES = ("theta", "standing", "margin", "zmargin")
CONFIDENCES = ("theta", "score")
RELIABILITY_RULES = ("agree", "standing", "margin", "agree+standing", "none")

#: The default choice rule, by measurement (R@1, MuSIC K=200 W=1; ``benchmarks/sequence_corridor.py``
#: and ``benchmarks/sequence_nordland.py``). Nordland dev, HOG + SAD, F=20: theta 0.842, standing
#: 0.901, margin 0.918, zmargin 0.941 (HOG+SIC alone 0.927); F=25: 0.892 / 0.952 / 0.966 / 0.973
#: (HOG+SIC 0.957). Corridor, four techniques: all four rules 1.000 at W=1. Between the two rules of
#: ALGORITHMS.md, margin beat standing here (ALGORITHMS.md's quick test had them level).
DEFAULT_RULE = "zmargin"
#: The default confidence, by measurement (zmargin rule, K=200 W=1): VPR-Bench / standard AUC with
#: "score" against "theta": Nordland dev MuSIC(hog,sad) F=25 0.997/0.970 vs 0.986/0.959, F=20
#: 0.997/0.938 vs 0.962/0.905; HOG+SIC F=20 0.998/0.925 vs 0.969/0.899, SAD+SIC 0.985/0.829 vs
#: 0.976/0.822; corridor MuSIC 1.0 either way, CALC+SIC F=20 0.950/0.719 vs 0.927/0.702, but
#: HOG+SIC F=20 0.948/0.786 vs 0.984/0.816. With the thesis rule "theta" is better (the preset).
DEFAULT_CONFIDENCE = "score"
#: The default reliability flag: the match agrees (within 2 places) with the sequence-predicted
#: place on 5 frames in a row. Measured precision of the flagged matches (coverage in brackets),
#: K=200 F=25 W=1, zmargin: Nordland dev MuSIC(hog,sad) 0.997 (0.92) against 0.973 for all matches,
#: HOG+SIC 0.996 (0.85) against 0.957; corridor HOG+SIC 1.000 (0.87) against 0.910. Standing >= 2
#: was less precise (0.977 / 0.981 / 0.934), margin-based flags covered far fewer frames.
DEFAULT_RELIABILITY = {"reliable_rule": "agree", "reliable_threshold": 2.0, "reliable_tol": 2,
                       "reliable_frames": 5}
#: parameter sets: the thesis's (ch. 5.2.3) and ours, chosen by measurement on corridor and Nordland
PRESETS = {
    "thesis": {"k": 200, "f": 20, "w": 1, "rule": "theta", "confidence": "theta"},
    "tuned": {"k": 200, "f": 25, "w": 1, "rule": "zmargin", "confidence": "score"},
}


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


class MuSIC:
    """Online MuSIC over ``techniques`` (names) for a map of ``n_places`` places.

    Keywords: ``k``, ``f``, ``w`` (SIC), ``rule`` (see module doc), ``confidence``, ``refine``,
    ``directions`` (``sic.py``), and the reliability options ``reliable_rule``,
    ``reliable_threshold``, ``reliable_tol``, ``reliable_frames``.
    """

    kind = "music"

    def __init__(self, techniques: Sequence[str], n_places: int, k: int = DEFAULT_K,
                 f: int = DEFAULT_F, w: int = DEFAULT_W, rule: str = DEFAULT_RULE,
                 confidence: str | None = None, refine: bool = False, directions: str = "forward",
                 reliable_rule: str = DEFAULT_RELIABILITY["reliable_rule"],
                 reliable_threshold: float = DEFAULT_RELIABILITY["reliable_threshold"],
                 reliable_tol: int = DEFAULT_RELIABILITY["reliable_tol"],
                 reliable_frames: int = DEFAULT_RELIABILITY["reliable_frames"]) -> None:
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
        self._bank = SICBank(n_places, len(techniques), k, f, w, refine, directions)
        self.reset()

    # -- configuration -----------------------------------------------------------------------
    @property
    def params(self) -> dict[str, Any]:
        b = self._bank
        return {"k": b.k_requested, "f": b.F, "w": b.W, "rule": self.rule,
                "confidence": self.confidence, "refine": b.refine, "directions": b.directions,
                "reliable_rule": self.reliable_rule, "reliable_threshold": self.reliable_threshold,
                "reliable_tol": self.reliable_tol, "reliable_frames": self.reliable_frames}

    @property
    def F(self) -> int:
        return self._bank.F

    @property
    def W(self) -> int:
        return self._bank.W

    def reset(self) -> None:
        self._bank.reset()
        self._frame = 0
        self._prev_match = -1
        self._agree_run = 0

    # -- online interface --------------------------------------------------------------------
    def wanted(self) -> list[str]:
        return list(self.techniques)

    def step(self, vectors: Mapping[str, Any]) -> FrameResult:
        ev = self.evaluate(vectors, self.techniques)
        return FrameResult(ev.match, ev.confidence, ev.technique, self.techniques, False,
                           self.techniques, self.judge(ev), ev.ranked, ev.failed, ev.frame,
                           ev.scores, ev.notes)

    # -- the algorithm -----------------------------------------------------------------------
    def evaluate(self, vectors: Mapping[str, Any], allowed: Sequence[str]) -> Evaluation:
        """Run SIC on the ``allowed`` techniques' vectors of this frame and choose one."""
        unknown = [name for name in vectors if name not in self._index]
        if unknown:
            raise ValueError(f"unknown technique(s) {unknown}; this method runs {list(self.techniques)}")
        t = self._frame
        self._frame += 1
        failed: list[str] = []
        notes: list[str] = []
        present: list[int] = []
        rows: list[np.ndarray] = []
        for name in allowed:
            if name not in vectors:
                failed.append(name)
                notes.append(f"{name} failed: no vector provided")
                continue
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
            return Evaluation(t, "", int(match), float("-inf"), pad_ranked([match]), tuple(failed),
                              tuple(notes))
        out = self._bank.observe(t, present, rows)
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
        return Evaluation(t, name, int(out.match[c]), conf, pad_ranked(out.ranked[c]), tuple(failed),
                          tuple(notes), {nm: float(s) for nm, s in zip(names, score)},
                          {nm: float(s) for nm, s in zip(names, out.theta_m)},
                          {nm: float(s) for nm, s in zip(names, out.current)},
                          standing=float(out.standing[c]), margin=float(out.margin[c] / n[c]))

    def judge(self, ev: Evaluation) -> bool:
        """The reliability flag of one evaluated frame (updates the agreement run)."""
        predicted = self._prev_match + 1 if self._prev_match >= 0 else None
        agrees = (predicted is not None and ev.technique != ""
                  and abs(ev.match - min(predicted, self.n_places - 1)) <= self.reliable_tol)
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
        state = {"kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
                 "params": self.params, "frame": self._frame, "prev_match": self._prev_match,
                 "agree_run": self._agree_run}
        state.update({f"sic_{k}": v for k, v in self._bank.state_arrays().items()})
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        if dict(state.get("params", {})) != self.params:
            raise ValueError(f"state dict params {state.get('params')} != {self.params}")
        self._bank.load_state_arrays({k[4:]: v for k, v in state.items() if k.startswith("sic_")})
        self._frame = int(state["frame"])
        self._prev_match = int(state["prev_match"])
        self._agree_run = int(state["agree_run"])


__all__ = ["MuSIC", "Evaluation", "RULES", "CONFIDENCES", "RELIABILITY_RULES", "DEFAULT_RULE",
           "DEFAULT_RELIABILITY", "N_RANKED"]
