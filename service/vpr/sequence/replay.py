"""Batch evaluation by replay: frames go one at a time through the same online object.

``replay(method, score_fn, n_frames)`` asks the method which techniques it wants, calls
``score_fn(technique, frame)`` for those only (so an adaptive method's saving is real when the
techniques run live), hands the vectors to ``method.step`` and collects the results. A ``score_fn``
that raises counts as a failure of that technique on that frame: the exception is passed to the
method as the failure marker.

``overhead_ms_per_query`` is the method's own time (``step``), technique scoring excluded
(thesis ch. 5.2.2), as the median over frames (the machine may be shared and noisy); the mean is in
``overhead_ms_mean``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .base import FrameResult, N_RANKED

ScoreFn = Callable[[str, int], Any]


@dataclass
class ReplayResult:
    matches: np.ndarray            # (Q,) int
    confidences: np.ndarray        # (Q,) float
    ranked: np.ndarray             # (Q, 10) int, -1 padded
    techniques: list[str]          # technique chosen per frame ("" when all failed)
    reselection_frames: list[int]  # frames that were part of a re-selection stage
    technique_runs: int            # total technique evaluations asked for
    reselections: int              # re-selection stages started after frame 0 (the first selection excluded)
    overhead_ms_per_query: float   # median of the method's own step time
    overhead_ms_mean: float
    reliable: np.ndarray           # (Q,) bool
    results: list[FrameResult] = field(default_factory=list)
    runs_per_technique: dict[str, int] = field(default_factory=dict)
    step_ms: np.ndarray = field(default_factory=lambda: np.empty(0))

    def finite_confidences(self) -> np.ndarray:
        """Confidences with ``-inf`` (frames where every technique failed) replaced by a value below
        every finite confidence, so precision-recall code that needs finite values accepts them."""
        c = self.confidences.copy()
        bad = ~np.isfinite(c)
        if bad.any():
            finite = c[~bad]
            c[bad] = (finite.min() - 1.0) if finite.size else 0.0
        return c

    def evaluate(self, gt) -> dict[str, Any]:
        """``service.vpr.metrics.evaluate`` of this replay against a ground truth."""
        from ..metrics import evaluate  # the metrics module is a sibling in the algorithm core

        return evaluate(self.matches, self.finite_confidences(), gt, self.ranked)

    def summary(self) -> dict[str, Any]:
        """JSON-able headline figures (no per-frame arrays)."""
        chosen: dict[str, int] = {}
        for t in self.techniques:
            chosen[t] = chosen.get(t, 0) + 1
        return {"frames": int(len(self.matches)), "technique_runs": int(self.technique_runs),
                "runs_per_technique": dict(self.runs_per_technique), "reselections": int(self.reselections),
                "reselection_frames": len(self.reselection_frames), "chosen": chosen,
                "overhead_ms_per_query": float(self.overhead_ms_per_query),
                "reliable_fraction": float(np.mean(self.reliable)) if len(self.reliable) else 0.0}


def replay(method, score_fn: ScoreFn, n_frames: int,
           progress: Callable[[int, int], None] | None = None, evidence=None) -> ReplayResult:
    """Run ``n_frames`` frames through ``method`` (from its current state) and collect the results.
    ``evidence``: optional (n_frames,) bool, False where a frame carries no evidence (``evidence.py``),
    passed to the methods that take it (SIC, MuSIC, A-MuSIC)."""
    if evidence is not None:
        evidence = np.asarray(evidence, dtype=bool)
        if evidence.shape != (n_frames,):
            raise ValueError(f"evidence has shape {evidence.shape}, expected ({n_frames},)")
    results: list[FrameResult] = []
    runs: dict[str, int] = {t: 0 for t in getattr(method, "techniques", ())}
    times = np.empty(n_frames)
    reselections = 0
    prev_reselected = False
    for q in range(n_frames):
        wanted = list(method.wanted())
        vectors: dict[str, Any] = {}
        for name in wanted:
            runs[name] = runs.get(name, 0) + 1
            try:
                vectors[name] = score_fn(name, q)
            except Exception as exc:  # a failing technique is data, not a crash
                vectors[name] = exc
        t0 = time.perf_counter()
        r = method.step(vectors) if evidence is None else method.step(vectors, evidence=bool(evidence[q]))
        times[q] = (time.perf_counter() - t0) * 1e3
        results.append(r)
        if r.reselected and not prev_reselected and q > 0:
            reselections += 1  # a stage started after the sequence start (the first selection is not one)
        prev_reselected = r.reselected
        if progress is not None:
            progress(q + 1, n_frames)
    ranked = np.array([r.ranked for r in results], dtype=np.int64).reshape(n_frames, N_RANKED)
    return ReplayResult(
        matches=np.array([r.match for r in results], dtype=np.int64),
        confidences=np.array([r.confidence for r in results], dtype=np.float64),
        ranked=ranked,
        techniques=[r.technique for r in results],
        reselection_frames=[q for q, r in enumerate(results) if r.reselected],
        technique_runs=int(sum(runs.values())),
        reselections=reselections,
        overhead_ms_per_query=float(np.median(times)) if n_frames else 0.0,
        overhead_ms_mean=float(np.mean(times)) if n_frames else 0.0,
        reliable=np.array([r.reliable for r in results], dtype=bool),
        results=results,
        runs_per_technique=runs,
        step_ms=times,
    )


def from_matrices(matrices: Mapping[str, np.ndarray]) -> ScoreFn:
    """A ``score_fn`` over precomputed (Q, N) similarity matrices, one per technique name."""
    mats = {name: np.asarray(m) for name, m in matrices.items()}
    shapes = {m.shape for m in mats.values()}
    if len(shapes) > 1 or any(len(s) != 2 for s in shapes):
        raise ValueError(f"matrices must all be (Q, N) of one shape, got {sorted(shapes)}")

    def score_fn(technique: str, frame: int) -> np.ndarray:
        try:
            return mats[technique][frame]
        except KeyError:
            raise KeyError(f"no matrix for technique {technique!r} (have {sorted(mats)})") from None

    return score_fn
