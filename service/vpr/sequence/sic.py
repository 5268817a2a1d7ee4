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

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..candidates import Candidates, check_candidates
from .base import AGREE_FRAMES, AGREE_TOL, FrameResult, check_state, clean_vector, pad_ranked
from .evidence import check_places
# SIC's parameters and per-technique state live in bank.py; they are part of SIC's interface here too.
from .bank import CLIPS as CLIPS, DEFAULT_CANDIDATES as DEFAULT_CANDIDATES, DEFAULT_CLIP as DEFAULT_CLIP
from .bank import DEFAULT_F as DEFAULT_F, DEFAULT_HOLD as DEFAULT_HOLD, DEFAULT_K as DEFAULT_K
from .bank import DEFAULT_PREDICT as DEFAULT_PREDICT, DEFAULT_W as DEFAULT_W, DIRECTIONS as DIRECTIONS
from .bank import FILL as FILL, FILLS as FILLS, KEEP_WHOLE_UP_TO as KEEP_WHOLE_UP_TO, THESIS as THESIS
from .bank import SICBank as SICBank, SICFrame as SICFrame, expected_maxima as expected_maxima
from .bank import resolve_candidates as resolve_candidates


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
