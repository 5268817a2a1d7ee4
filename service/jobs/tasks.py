"""What a job does, once a worker process runs it: train a map version, or evaluate methods on it.

Both are plain functions of the job's parameters, a models store and a progress callback; they
know nothing of processes or the queue (see :mod:`service.jobs.worker` for that). A progress
callback that raises stops the work there (that is how cancellation reaches a training between
epochs); the store then leaves the version ``failed`` with no artifacts.

Job parameters (``jobs.params``), as the API writes them:

* ``train``: ``{"map", "version", "techniques": [...], "params": {technique: {...}}, "seed"}``.
* ``evaluate``: ``{"map", "version", "methods": [...], "queries_dir" | "query_recording",
  "tolerance" | "ground_truth" | "ground_truth_radius_m", "query_poses", "seed", "technique_params",
  "output_dir"}``; the result is ``vprloc eval``'s JSON document, and ``output_dir`` receives
  ``results.json``, ``pr.png`` and, when a method chooses techniques, ``selection.png``.
  ``query_recording``: ``{"path", "image_topic", "pose_topic", "every", "max_pixels", "max_bytes"}``
  (all but the first two optional), a recording whose frames
  are the queries (:func:`service.recordings.read_recording`; with a pose topic its poses are the
  query poses). ``query_poses`` (:meth:`service.vpr.poses.Poses.to_json`): the poses of the queries
  of ``queries_dir``. With query poses and a version whose places have poses, every method also
  reports the position error in metres; ``ground_truth_radius_m`` makes the ground truth the
  places within that many metres of each query.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ..store.models_store import FitFunction, ModelsStore
from ..vpr.evaluation import TechniqueRun, evaluate_methods, fit_and_score, score_fitted, techniques_of
from ..vpr.metrics import GroundTruth
from ..vpr.poses import Poses, PosesError
from ..vpr.position_error import ground_truth_from_poses

#: ``progress(fraction, stage, message)``, the models store's convention.
Progress = Callable[[float, str, str], None]

#: Files an evaluation writes to its output folder.
RESULTS_JSON = "results.json"
PR_PLOT = "pr.png"
SELECTION_PLOT = "selection.png"


def train(store: ModelsStore, params: Mapping[str, Any], progress: Progress,
          fit: FitFunction | None = None) -> dict[str, Any]:
    """Train the version named by ``params``; returns a summary for the job's result.

    ``fit`` (default: in this process) is how each technique is fitted, see
    :meth:`ModelsStore.train_version`; the Ray executor passes one that trains on a cluster.
    """
    info = store.train_version(
        params["map"], int(params["version"]), techniques=list(params["techniques"]),
        params=params.get("params") or {}, progress=progress, seed=int(params.get("seed", 0)), fit=fit,
    )
    return {
        "map": info.map, "version": info.version, "status": info.status,
        "techniques": {name: {"fit_seconds": r.fit_seconds, "bytes": r.bytes} for name, r in info.techniques.items()},
    }


def ground_truth_of(params: Mapping[str, Any], n_queries: int, n_references: int,
                    reference_poses: Poses | None = None, query_poses: Poses | None = None) -> GroundTruth:
    """The job's ground truth: the given ``query_to_reference`` lists, the places within
    ``ground_truth_radius_m`` of each query (from the poses), or aligned within ``tolerance``."""
    if params.get("ground_truth") is not None:
        gt = GroundTruth.from_json(params["ground_truth"], n_references=n_references)
    elif params.get("ground_truth_radius_m") is not None:
        if reference_poses is None or query_poses is None:
            raise PosesError("a ground truth from poses needs the poses of the map's places and of the queries")
        gt = ground_truth_from_poses(reference_poses, query_poses, float(params["ground_truth_radius_m"]))
    else:
        gt = GroundTruth.from_tolerance(n_queries, n_references, int(params.get("tolerance", 1)))
    gt.validate(n_queries, n_references)
    return gt


def _at(progress: Progress, fraction: float, stage: str) -> Callable[[str], None]:
    """A message-only progress callback that reports at a fixed fraction and stage."""
    return lambda message: progress(fraction, stage, message)


def evaluate(store: ModelsStore, params: Mapping[str, Any], progress: Progress) -> dict[str, Any]:
    """Evaluate ``params["methods"]`` on the queries against the map version; returns the CLI's JSON.

    Techniques the version has trained are loaded from its artifacts (the model robots localize
    with); any other technique a method needs is fitted on the version's references with the job's
    seed and parameters, as ``vprloc eval`` fits it.
    """
    from ..plots import plot_pr_curves, plot_selection

    map_name, version = params["map"], int(params["version"])
    methods = list(params["methods"])
    seed = int(params.get("seed", 0))
    technique_params = params.get("technique_params") or {}
    info = store.version_info(map_name, version)
    trained = dict(info.techniques) if info.ready else {}
    progress(0.01, "references", f"decoding {info.n_places} reference images")
    references = store.encoded_references(map_name, version)  # decoded per technique, as in serving
    queries, query_poses, label = _queries(params, progress)
    reference_poses = None
    if query_poses is not None:
        reference_poses = store.place_poses(map_name, version)
        if reference_poses is None:
            raise PosesError(f"map '{map_name}' v{version} has no poses: the position error needs the places' poses")
    gt = ground_truth_of(params, len(queries), len(references), reference_poses, query_poses)
    needed = techniques_of(methods)
    runs: dict[str, TechniqueRun] = {}
    for i, name in enumerate(needed):
        fraction = 0.05 + 0.85 * i / len(needed)
        stage = f"score:{name}"
        if name in trained:
            progress(fraction, stage, f"{name}: loading the trained model, scoring {len(queries)} queries")
            technique = store.load_artifact(map_name, version, name)
            runs[name] = score_fitted(name, technique, queries, trained[name].fit_seconds)
        else:
            progress(fraction, stage, f"{name}: not trained in v{version}; fitting on the references")
            runs[name] = fit_and_score(name, references, queries, seed, technique_params.get(name),
                                       progress=_at(progress, fraction, stage))
    progress(0.9, "methods", f"evaluating {len(methods)} method(s)")
    results = evaluate_methods(methods, runs, gt, progress=lambda msg: progress(0.9, "methods", msg),
                               reference_poses=reference_poses, query_poses=query_poses)
    doc = {
        "dataset": {"map": map_name, "version": version, "query": label,
                    "n_references": len(references), "n_queries": len(queries),
                    **({} if query_poses is None else {"query_poses": query_poses.describe()})},
        "seed": seed,
        "methods": {name: res.to_dict(per_query=True) for name, res in results.items()},
    }
    out = Path(params["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    progress(0.95, "plots", "drawing the PR curves and the selection pattern")
    plot_pr_curves(results, gt, str(out / PR_PLOT))
    plots = [PR_PLOT]
    if plot_selection(results, str(out / SELECTION_PLOT)):
        plots.append(SELECTION_PLOT)
    (out / RESULTS_JSON).write_text(json.dumps(doc, indent=1))
    doc["plots"] = plots
    return doc


def _queries(params: Mapping[str, Any], progress: Progress) -> tuple[Any, Poses | None, str]:
    """(the queries as a traversal, their poses or None, a label) from ``queries_dir`` or
    ``query_recording`` (see the module docstring)."""
    from ..vpr.datasets import read_traversal

    recording = params.get("query_recording")
    if recording is not None:
        from ..recordings import Limits, read_recording

        progress(0.03, "queries", f"reading {recording['image_topic']} of the recording {Path(recording['path']).name}")
        limits = Limits(**{k: int(recording[k]) for k in ("max_pixels", "max_bytes") if recording.get(k)})
        rec = read_recording(recording["path"], recording["image_topic"], recording.get("pose_topic"),
                             every=recording.get("every"), limits=limits)
        label = str(params.get("query_label") or f"{Path(recording['path']).name}:{recording['image_topic']}")
        return rec.encoded(), rec.poses, label
    progress(0.03, "queries", f"reading the queries in {params['queries_dir']}")
    _, queries = read_traversal(params["queries_dir"])
    poses = Poses.from_json(params["query_poses"]) if params.get("query_poses") is not None else None
    return queries, poses, str(params.get("query_label") or params["queries_dir"])
