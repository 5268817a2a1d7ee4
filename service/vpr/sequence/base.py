"""Shared plumbing of the sequence layer: the per-frame result, input checking, single-frame matching.

Every sequence method in this package is an *online* object with the same interface, so a serving
layer (one object per robot) and the batch evaluation (:func:`~service.vpr.sequence.replay.replay`)
drive them identically:

- ``techniques`` -- the tuple of technique names the method was built over;
- ``wanted() -> list[str]`` -- the techniques it wants scored on the next frame;
- ``step(vectors) -> FrameResult`` -- one frame: ``vectors`` maps each wanted technique to its
  similarity vector (length N, higher = more similar), or to ``None`` / an exception instance when the
  technique failed on this frame (the method goes on with the others and lists it in ``failed``);
- ``reset()`` -- forget the sequence (a new traversal starts);
- ``state_dict()`` / ``load_state_dict()`` -- plain JSON-able values plus numpy arrays.

Input handling (decisions recorded here, they apply to every method):

- A vector of the wrong shape, or with no finite entry at all, counts as a *failure* of that technique
  on that frame (it is reported in ``FrameResult.failed`` with the reason in ``FrameResult.notes``).
- Non-finite entries (NaN, +-inf) in an otherwise usable vector are replaced by the smallest finite
  value of the vector: an entry the technique could not score is treated as "least similar". This is
  noted in ``FrameResult.notes``.
- A constant vector carries no information about the place. It is not a failure: SIC stores it as a
  row of zeros (z-scored it is 0 everywhere, Eq. 5.3 with sigma = 0 taken as "no evidence"), and the
  method avoids choosing such a technique when another one has information (see ``sic.py``).

This module imports nothing from the rest of ``service`` and does no I/O.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

import numpy as np

from ._kernels import finite_sum

#: how many ranked candidates every method exposes (Recall@5 / Recall@10 need 10)
N_RANKED = 10
#: The ``"agree"`` reliability flag of SIC, MuSIC and A-MuSIC: the match lies within ``AGREE_TOL`` places of
#: the previous match moved one place forward, on ``AGREE_FRAMES`` frames in a row. Chosen on the
#: Nordland tuning block (places 0..999; ``benchmarks/tuning/sequence.py reliable``,
#: ``results/tuning/reliable.json``, with the default sequence parameters): the most mean
#: coverage with a precision of the flagged matches >= 0.99 for MuSIC and for SIC of each of
#: RegionDrosoNet, HOG and SAD. Minimum precision / mean coverage: 8 frames +-2 0.990 / 0.974 (just
#: under 0.99), 12 frames +-2 0.994 / 0.965 (the default; MuSIC 1.000 / 0.980), 12 frames +-1 0.993 /
#: 0.928, 20 frames +-1 1.000 / 0.890. Frames that carry no evidence (a robot
#: standing still, a blank frame) hold the flag when the caller says so (``evidence.py``). The single-frame, SeqSLAM
#: and MPF flag (:class:`SequenceAgreement`) keeps 5 frames +-2: it was not re-measured.
AGREE_TOL = 2
AGREE_FRAMES = 12


@dataclass(frozen=True)
class FrameResult:
    """What a sequence method says about one frame.

    ``ranked`` holds the best ``N_RANKED`` place indices, best first (``ranked[0] == match``), padded
    with -1 when the map has fewer places. ``confidence`` is the value a precision-recall sweep
    thresholds (higher = more confident); ``-inf`` when no technique produced a vector this frame.
    """

    match: int
    confidence: float
    technique: str
    active: tuple[str, ...]
    reselected: bool
    next_wanted: tuple[str, ...]
    reliable: bool
    ranked: tuple[int, ...]
    failed: tuple[str, ...] = ()
    #: frame index within the current sequence (0 after ``reset()``)
    frame: int = 0
    #: per-technique choice score of this frame (the rule the method selects by), for inspection
    scores: Mapping[str, float] = field(default_factory=dict)
    #: human-readable remarks: why a technique failed, replaced NaNs, constant vectors ...
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        d = asdict(self)
        d["scores"] = {k: float(v) for k, v in self.scores.items()}
        return d


def only_technique(techniques: tuple[str, ...], vectors: Mapping[str, Any]) -> str:
    """The one technique of a single-technique method; ValueError if ``vectors`` names another."""
    (name,) = techniques
    unknown = [k for k in vectors if k != name]
    if unknown:
        raise ValueError(f"unknown technique(s) {unknown}; this method runs {name!r}")
    return name


def is_failure(value: Any) -> bool:
    """``None`` or an exception instance marks a technique that failed on this frame."""
    return value is None or isinstance(value, BaseException)


def failure_reason(value: Any) -> str:
    if value is None:
        return "no vector (None)"
    return f"{type(value).__name__}: {value}"


def clean_vector(name: str, value: Any, n_places: int) -> tuple[np.ndarray | None, str | None]:
    """Check one technique's input for one frame.

    Returns ``(vector, note)``: ``vector`` is a C-contiguous float32 or float64 array (float32 input
    is kept as it is, anything else becomes float64) of length ``n_places`` with only finite values,
    or ``None`` when the technique counts as failed; ``note`` explains a failure or a repair.
    """
    if is_failure(value):
        return None, f"{name} failed: {failure_reason(value)}"
    try:
        v = np.asarray(value)
        if v.dtype != np.float32 and v.dtype != np.float64:
            v = v.astype(np.float64)
    except (TypeError, ValueError) as exc:
        return None, f"{name} failed: not a numeric vector ({exc})"
    if v.shape != (n_places,):
        return None, f"{name} failed: vector of shape {v.shape}, expected ({n_places},)"
    if not v.flags.c_contiguous:
        v = np.ascontiguousarray(v)
    if math.isfinite(finite_sum(v)):  # one cheap pass; a finite sum means no NaN/inf
        return v, None
    finite = np.isfinite(v)
    if finite.all():  # the sum overflowed, the values are fine
        return v, None
    n_bad = int(v.size - finite.sum())
    if n_bad == v.size:
        return None, f"{name} failed: no finite value in the vector"
    v = np.where(finite, v, v[finite].min())
    return v, f"{name}: {n_bad} non-finite value(s) replaced by the vector's minimum"


def top_indices(values: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` largest values, largest first (stable for ties: lower index first)."""
    n = min(n, values.shape[-1])
    if n <= 0:
        return np.empty(0, dtype=np.int64)
    if n < values.shape[-1]:
        part = np.argpartition(-values, n - 1)[:n]
    else:
        part = np.arange(values.shape[-1])
    order = np.lexsort((part, -values[part]))
    return part[order].astype(np.int64)


def pad_ranked(indices, n: int = N_RANKED) -> tuple[int, ...]:
    out = [int(i) for i in indices][:n]
    return tuple(out + [-1] * (n - len(out)))


class SingleFrame:
    """No sequence information: the match is the best-scoring place of one technique.

    This is what a plain technique name means in a method spec. The confidence is the best
    similarity itself (VPR-Bench's convention for single-frame techniques); ``reliable`` is the
    sequence-agreement flag (:class:`SequenceAgreement`).
    """

    kind = "single"

    def __init__(self, technique: str, n_places: int) -> None:
        if n_places < 1:
            raise ValueError("n_places must be >= 1")
        self.techniques = (str(technique),)
        self.n_places = int(n_places)
        self.reset()

    def reset(self) -> None:
        self._frame = 0
        self._agree = SequenceAgreement(self.n_places)

    def wanted(self) -> list[str]:
        return list(self.techniques)

    def step(self, vectors: Mapping[str, Any]) -> FrameResult:
        name = only_technique(self.techniques, vectors)
        v, note = clean_vector(name, vectors.get(name), self.n_places)
        frame = self._frame
        self._frame += 1
        notes = (note,) if note else ()
        if v is None:
            self._agree.update(0, valid=False)
            return FrameResult(0, float("-inf"), "", self.techniques, False, self.techniques, False,
                               pad_ranked([]), (name,), frame, {}, notes)
        ranked = top_indices(v, N_RANKED)
        m = int(ranked[0])
        return FrameResult(m, float(v[m]), name, self.techniques, False, self.techniques,
                           self._agree.update(m), pad_ranked(ranked), (), frame, {name: float(v[m])},
                           notes)

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
                "frame": self._frame, **self._agree.state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        self._frame = int(state["frame"])
        self._agree.load(state)


class SequenceAgreement:
    """The ``"agree"`` reliability flag of ``music.py`` for the methods without their own signal
    (single frame, SeqSLAM, MPF): a match is reliable when, for ``frames`` frames in a row, it lay
    within ``tol`` places of the previous match moved one place forward."""

    def __init__(self, n_places: int, tol: int = 2, frames: int = 5) -> None:
        self.n_places, self.tol, self.frames = int(n_places), int(tol), int(frames)
        self.reset()

    def reset(self) -> None:
        self.prev = -1
        self.run = 0

    def update(self, match: int, valid: bool = True) -> bool:
        agrees = valid and self.prev >= 0 and abs(match - min(self.prev + 1, self.n_places - 1)) <= self.tol
        self.run = self.run + 1 if agrees else 0
        self.prev = int(match)
        return valid and self.run >= self.frames

    def state(self) -> dict[str, int]:
        return {"prev_match": self.prev, "agree_run": self.run}

    def load(self, state: Mapping[str, Any]) -> None:
        self.prev = int(state.get("prev_match", -1))
        self.run = int(state.get("agree_run", 0))


def check_state(state: Mapping[str, Any], kind: str, techniques, n_places: int) -> None:
    """Refuse a state dict saved by a differently configured method."""
    if state.get("kind") != kind:
        raise ValueError(f"state dict is for {state.get('kind')!r}, not {kind!r}")
    if tuple(state.get("techniques", ())) != tuple(techniques):
        raise ValueError(f"state dict techniques {state.get('techniques')} != {list(techniques)}")
    if int(state.get("n_places", -1)) != n_places:
        raise ValueError(f"state dict n_places {state.get('n_places')} != {n_places}")
