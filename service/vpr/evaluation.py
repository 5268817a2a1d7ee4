"""Side-by-side evaluation of VPR methods on one reference/query pair (thesis ch. 2.1.6, 4.3.2, 5.2.2).

A *method* is either a single technique (``hog``, ``region_drosonet``, a precomputed matrix's name)
or a sequence method over techniques (``sic(hog)``, ``music(hog,sad)``, ``a_music(...)``,
``seqslam(sad)``, ``mpf(...)``; see :mod:`service.vpr.sequence.spec`). Each technique is fitted and
scored once, however many methods use it.

Timing follows the thesis: a technique's ``ms_per_query`` is the median single-query time from the
decoded image to its similarity vector (pre-processing included, ch. 4.3.2), measured on a sample of
queries; the bulk of the scoring runs batched. A sequence method's ``ms_per_query`` is its own
overhead plus the measured cost of the technique evaluations it actually asked for, per query
(ch. 5.2.2 reports the same sum).

With the poses of the map's places and of the queries (:mod:`service.vpr.poses`), every method also
gets the position error of its matches in metres (:mod:`service.vpr.position_error`): the median and
the share within 5, 10 and 25 m, beside R@1 and the AUCs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .images import EncodedImages, images_for
from .metrics import GroundTruth, evaluate
from .poses import Poses, PosesError, check_comparable
from .position_error import position_error_summary
from .techniques import Technique, make_technique, technique_class, trainable_names

Images = Sequence[np.ndarray] | EncodedImages
"""Decoded images, or a traversal kept encoded and decoded per technique's declared input."""

Progress = Callable[[str], None]
TIMING_SAMPLE = 25  # queries timed one by one for ms_per_query


@dataclass
class TechniqueRun:
    """One technique fitted on the references and scored on every query."""

    name: str
    similarity: np.ndarray  # (Q, N) float32
    ms_per_query: float | None = None
    fit_seconds: float | None = None
    model_bytes: int | None = None
    technique: Technique | None = None


@dataclass
class MethodResult:
    """Metrics plus per-query answers of one method."""

    name: str
    metrics: dict
    matches: np.ndarray
    confidences: np.ndarray
    extra: dict = field(default_factory=dict)
    chosen: list[str] | None = None  # technique chosen per frame (sequence methods)
    reselection_frames: list[int] | None = None

    def to_dict(self, per_query: bool = True) -> dict:
        out = dict(self.metrics)
        out.update(self.extra)
        if per_query:
            out["per_query"] = {"match": self.matches.tolist(), "confidence": self.confidences.tolist()}
            if self.chosen is not None:
                out["per_query"]["technique"] = self.chosen
                out["per_query"]["reselection_frames"] = self.reselection_frames
        return out


def fit_and_score(
    name: str,
    references: Images,
    queries: Images,
    seed: int = 0,
    params: Mapping | None = None,
    progress: Progress | None = None,
) -> TechniqueRun:
    """Fit technique ``name`` on the references and score every query."""
    say = progress or (lambda _msg: None)
    kwargs = dict(params or {})
    if technique_class(name).seeded:
        kwargs.setdefault("seed", seed)
    technique = make_technique(name, **kwargs)
    say(f"{name}: fitting on {len(references)} references")
    t0 = time.perf_counter()
    technique.fit(images_for(references, technique.input_spec()), progress=lambda frac, msg: say(f"{name}: {msg}"))
    fit_seconds = time.perf_counter() - t0
    say(f"{name}: scoring {len(queries)} queries")
    return score_fitted(name, technique, queries, fit_seconds)


def score_fitted(
    name: str, technique: Technique, queries: Images, fit_seconds: float | None = None
) -> TechniqueRun:
    """Score every query with a fitted (or loaded) technique: batched for the similarity matrix, and
    ``ms_per_query`` = median single-query time over a sample, after a warm-up (ch. 4.3.2)."""
    queries = images_for(queries, technique.input_spec())  # as serving decodes a frame for it
    similarity = np.concatenate([technique.score_batch(queries[i:i + 256]) for i in range(0, len(queries), 256)])
    sample = queries[: min(TIMING_SAMPLE, len(queries))]
    technique.score(sample[0])  # warm-up (compiled kernels, caches)
    times = []
    for image in sample:
        t = time.perf_counter()
        technique.score(image)
        times.append(time.perf_counter() - t)
    return TechniqueRun(
        name=name, similarity=similarity, ms_per_query=float(np.median(times) * 1e3), fit_seconds=fit_seconds,
        model_bytes=technique.nbytes(), technique=technique,
    )


def techniques_of(methods: Sequence[str]) -> list[str]:
    """The techniques a list of methods needs, in first-use order."""
    from .sequence.spec import parse as parse_method

    seen: dict[str, None] = {}
    for method in methods:
        for tech in parse_method(method).techniques:
            seen.setdefault(tech, None)
    return list(seen)


def evaluate_methods(
    methods: Sequence[str],
    runs: Mapping[str, TechniqueRun],
    gt: GroundTruth,
    progress: Progress | None = None,
    reference_poses: Poses | None = None,
    query_poses: Poses | None = None,
) -> dict[str, MethodResult]:
    """Evaluate every method on already scored techniques; sequence methods replay frame by frame.

    ``reference_poses`` (one per place) with ``query_poses`` (one per query): each method's metrics
    also hold its position error (:func:`service.vpr.position_error.position_error_summary`)."""
    from .sequence.replay import from_matrices, replay
    from .sequence.spec import build as build_method
    from .sequence.spec import parse as parse_method

    say = progress or (lambda _msg: None)
    n_queries = next(iter(runs.values())).similarity.shape[0]
    n_places = next(iter(runs.values())).similarity.shape[1]
    gt.validate(n_queries, n_places)
    check_poses(reference_poses, query_poses, n_places, n_queries)
    results: dict[str, MethodResult] = {}
    for method in methods:
        spec = parse_method(method)
        if spec.kind == "single":
            run = runs[spec.techniques[0]]
            s = run.similarity
            matches = s.argmax(axis=1)
            confidences = s[np.arange(n_queries), matches].astype(np.float64)
            ranked = _top10(s)
            extra = {"ms_per_query": run.ms_per_query, "fit_seconds": run.fit_seconds,
                     "model_bytes": run.model_bytes, "technique_runs": n_queries}
            results[method] = MethodResult(method, evaluate(matches, confidences, gt, ranked), matches,
                                           confidences, extra)
            continue
        costs = {t: ms for t in spec.techniques if (ms := runs[t].ms_per_query) is not None}
        obj = build_method(spec, n_places=n_places, costs=costs or None)
        say(f"{method}: replaying {n_queries} frames")
        rep = replay(obj, from_matrices({t: runs[t].similarity for t in spec.techniques}), n_queries)
        tech_ms = sum(
            (runs[t].ms_per_query or 0.0) * count for t, count in rep.runs_per_technique.items()
        ) / n_queries
        fit = [f for t in spec.techniques if (f := runs[t].fit_seconds) is not None]
        size = [b for t in spec.techniques if (b := runs[t].model_bytes) is not None]
        extra = {
            "ms_per_query": tech_ms + rep.overhead_ms_per_query if costs else None,
            "fit_seconds": float(sum(fit)) if fit else None,
            "model_bytes": int(sum(size)) if size else None,
            "technique_runs": rep.technique_runs,
            "reselections": rep.reselections,
            "overhead_ms_per_query": rep.overhead_ms_per_query,
        }
        if len(rep.reliable):
            extra["reliable_fraction"] = float(np.mean(rep.reliable))
            ok = gt.correct_mask(rep.matches[:, None])[:, 0]
            extra["reliable_precision"] = float(ok[rep.reliable].mean()) if rep.reliable.any() else None
        results[method] = MethodResult(
            method, evaluate(rep.matches, rep.finite_confidences(), gt, rep.ranked), rep.matches,
            rep.finite_confidences(), extra,
            chosen=list(rep.techniques), reselection_frames=[int(f) for f in rep.reselection_frames],
        )
    if reference_poses is not None and query_poses is not None:
        for res in results.values():
            res.metrics.update(position_error_summary(reference_poses, res.matches, query_poses))
    return results


def check_poses(reference_poses: Poses | None, query_poses: Poses | None, n_places: int, n_queries: int) -> None:
    """Both or neither, one per place and one per query, comparable; :class:`PosesError` otherwise."""
    if (reference_poses is None) != (query_poses is None):
        raise PosesError("the position error needs the poses of both the places and the queries")
    if reference_poses is None or query_poses is None:
        return
    if len(reference_poses) != n_places:
        raise PosesError(f"{len(reference_poses)} place poses for {n_places} places")
    if len(query_poses) != n_queries:
        raise PosesError(f"{len(query_poses)} query poses for {n_queries} queries")
    check_comparable(reference_poses, query_poses)


def _top10(similarity: np.ndarray) -> np.ndarray:
    k = min(10, similarity.shape[1])
    part = np.argpartition(-similarity, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(similarity, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def run_live(
    methods: Sequence[str],
    references: Sequence[np.ndarray],
    queries: Sequence[np.ndarray],
    gt: GroundTruth,
    seed: int = 0,
    technique_params: Mapping[str, Mapping] | None = None,
    progress: Progress | None = None,
    reference_poses: Poses | None = None,
    query_poses: Poses | None = None,
) -> tuple[dict[str, MethodResult], dict[str, TechniqueRun]]:
    """Fit and score every technique the methods need, then evaluate the methods (with the position
    error when the poses are given, see :func:`evaluate_methods`)."""
    gt.validate(len(queries), len(references))
    check_poses(reference_poses, query_poses, len(references), len(queries))
    needed = techniques_of(methods)
    live = trainable_names()
    unknown = [t for t in needed if t not in live]
    if unknown:
        raise ValueError(f"unknown technique(s) {', '.join(unknown)}; live techniques are {', '.join(live)}")
    params = technique_params or {}
    runs = {t: fit_and_score(t, references, queries, seed, params.get(t), progress) for t in needed}
    return evaluate_methods(methods, runs, gt, progress, reference_poses, query_poses), runs


def run_precomputed(
    methods: Sequence[str],
    matrices: Mapping[str, np.ndarray],
    gt: GroundTruth,
    progress: Progress | None = None,
    reference_poses: Poses | None = None,
    query_poses: Poses | None = None,
) -> dict[str, MethodResult]:
    """Evaluate methods over stored similarity matrices (queries x references, higher = more similar)."""
    needed = techniques_of(methods)
    missing = [t for t in needed if t not in matrices]
    if missing:
        raise ValueError(
            f"no precomputed matrix for {', '.join(missing)} (available: {', '.join(sorted(matrices))})"
        )
    shapes = {matrices[t].shape for t in needed}
    if len(shapes) != 1:
        raise ValueError(f"precomputed matrices disagree in shape: {sorted(shapes)}")
    runs = {t: TechniqueRun(t, np.asarray(matrices[t], dtype=np.float32)) for t in needed}
    return evaluate_methods(methods, runs, gt, progress, reference_poses, query_poses)
