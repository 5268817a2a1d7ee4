"""Evaluations: a query traversal plus ground truth against a map version, every method side by side.

Everything is checked before anything is stored or built: the methods' syntax and their parameters
against the map's size (:func:`check_methods`), the technique parameters against their bounds
(:func:`check_technique_params`), a server-side query folder against the allowed dataset roots
(:func:`dataset_folder`), the ground truth against the queries and the map (:func:`check_ground_truth`).
Then the job is queued (:func:`submit`); its results are ``vprloc eval``'s JSON document
(:func:`results`) plus the PR-curve and selection-pattern PNGs (:data:`PLOTS`).
"""
from __future__ import annotations

import json
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import select

from ..auth import Principal
from ..db.models import Evaluation, Job, JobKind
from ..jobs import tasks
from ..store.models_store import VersionInfo
from ..vpr.datasets import list_images
from ..vpr.evaluation import techniques_of
from ..vpr.metrics import GroundTruth
from ..vpr.sequence.spec import check as check_method
from ..vpr.sequence.spec import parse as parse_method
from ..vpr.sequence.spec import split_methods
from ..vpr.techniques import technique_class, trainable_names
from . import jobs
from .context import OpsContext
from .errors import Invalid, NotFound, TooLarge

#: Largest ground-truth JSON accepted.
MAX_GROUND_TRUTH_BYTES = 64 << 20
#: An evaluation's plots: key -> file name in its output folder.
PLOTS = {"pr": tasks.PR_PLOT, "selection": tasks.SELECTION_PLOT}


def check_methods(text: str, n_places: int | None = None) -> list[str]:
    """``vprloc eval``'s --methods, checked: known syntax, live techniques only and, given the map's
    size, parameters in range for it (:func:`service.vpr.sequence.spec.check`; nothing is built)."""
    try:
        methods = split_methods(text)
        for method in methods:
            spec = parse_method(method)
            if n_places is not None:
                check_method(spec, n_places)
        needed = techniques_of(methods)
    except ValueError as err:
        raise Invalid(f"methods: {err}") from err
    live = trainable_names()
    unknown = [t for t in needed if t not in live]
    if unknown:
        raise Invalid(f"methods: unknown technique(s) {', '.join(unknown)}; live techniques are {', '.join(live)}")
    return methods


def check_technique_params(text: str | None, methods: list[str], trained: Collection[str], version: int) -> dict:
    """``technique_params`` as ``{technique: {parameter: value}}``, checked without building anything:
    each technique must be one the methods use and not trained in the version (a trained technique is
    evaluated from its model file, as robots use it), and its parameters known and in their bounds
    (:meth:`service.vpr.techniques.Technique.check_params`)."""
    if not text:
        return {}
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise Invalid(f"technique_params: not valid JSON ({err})") from err
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise Invalid("technique_params: expected {technique: {parameter: value}}")
    needed = techniques_of(methods)
    for name, params in doc.items():
        if name not in needed:
            raise Invalid(f"technique_params: {str(name)[:64]!r} is not used by the methods ({', '.join(needed)})")
        if name in trained:
            raise Invalid(f"technique_params: {name} is trained in v{version} and evaluated from its "
                          "model file; parameters apply only to techniques fitted for the evaluation")
        try:
            technique_class(name).check_params(params)
        except ValueError as err:
            raise Invalid(f"technique_params: {err}") from err
    return doc


def dataset_folder(query_path: str, roots: Sequence[Path]) -> tuple[Path, int]:
    """The server-side query folder an admin named, and its number of images; :class:`Invalid` unless
    it is an existing folder of images under one of the allowed dataset roots (``VPRLOC_DATASET_ROOTS``),
    symbolic links resolved first (a link cannot lead out of the roots)."""
    if not roots:
        raise Invalid("query_path is disabled on this server: no dataset roots are configured "
                      "(VPRLOC_DATASET_ROOTS / vprloc serve --dataset-root); upload the queries instead")
    folder = Path(query_path)
    if not folder.is_absolute():
        raise Invalid(f"query_path {query_path!r} is not an absolute path")
    try:
        real = folder.resolve(strict=True)
    except (OSError, RuntimeError):
        real = None
    allowed = [root.resolve() for root in roots]
    if real is None or not any(real == root or root in real.parents for root in allowed):
        raise Invalid("query_path is not a folder under the server's dataset roots")
    try:
        n_queries = len(list_images(real))
    except (OSError, ValueError) as err:
        raise Invalid(f"query_path is not a folder of images ({type(err).__name__})") from err
    return real, n_queries


def check_ground_truth(data: bytes | None, tolerance: int | None, n_queries: int, n_references: int) -> dict | None:
    """The ground truth as job parameters (None: the tolerance); :class:`Invalid` when it does not fit
    the queries and the map, :class:`TooLarge` over :data:`MAX_GROUND_TRUTH_BYTES`."""
    if data is not None and tolerance is not None:
        raise Invalid("give either tolerance or a ground_truth file, not both")
    try:
        if data is None:
            GroundTruth.from_tolerance(n_queries, n_references, 1 if tolerance is None else tolerance)
            return None
        if len(data) > MAX_GROUND_TRUTH_BYTES:
            raise TooLarge(f"ground_truth is {len(data)} bytes; the limit is {MAX_GROUND_TRUTH_BYTES}")
        doc = json.loads(data)
        if not isinstance(doc, dict):
            raise ValueError('expected a JSON object {"query_to_reference": [[...], ...]}')
        gt = GroundTruth.from_json(doc, n_references=n_references)
        gt.validate(n_queries, n_references)
        return doc
    except TooLarge:
        raise
    except (ValueError, TypeError, KeyError) as err:
        raise Invalid(f"ground truth: {err}") from err


def save_queries(root: Path, images: list[tuple[str, bytes]]) -> Path:
    """Write validated query images in route order as ``000000<ext>`` ... under ``root/queries``."""
    folder = root / "queries"
    folder.mkdir(parents=True)
    digits = max(6, len(str(len(images))))
    for i, (name, data) in enumerate(images):
        (folder / f"{i:0{digits}d}{Path(name).suffix.lower()}").write_bytes(data)
    return folder


def submit(ops: OpsContext, info: VersionInfo, params: dict[str, Any], principal: Principal | None = None) -> Job:
    """Queue the evaluation job of checked ``params`` on the map version ``info``, recording who starts it."""
    return jobs.submit(ops, JobKind.EVALUATE, info, params, principal)


def list_evaluations(ops: OpsContext, limit: int = 50, offset: int = 0) -> list[Job]:
    """Evaluation jobs, newest first."""
    return jobs.list_jobs(ops, JobKind.EVALUATE, limit=limit, offset=offset)


def get(ops: OpsContext, job_id: int) -> Job:
    """One evaluation job (JobNotFound otherwise)."""
    return jobs.get(ops, job_id, JobKind.EVALUATE)


def results(ops: OpsContext, job_id: int) -> dict | None:
    """A finished evaluation's results (``vprloc eval``'s JSON), None before then."""
    with ops.db() as session:
        row = session.scalars(select(Evaluation).where(Evaluation.job_id == job_id)).first()
        return row.results if row else None


def plot_path(job: Job, plot: str) -> Path:
    """The PNG file of one of a finished evaluation's :data:`PLOTS`; :class:`NotFound` until it has it."""
    filename = PLOTS[plot]
    if filename not in (job.result or {}).get("plots", []):
        raise NotFound(f"evaluation {job.id} has no {plot} plot (status {job.status.value})")
    return Path(job.params["output_dir"]) / filename


def delete(ops: OpsContext, job_id: int, principal: Principal | None = None) -> Job:
    """Delete a finished evaluation: its job, results, uploaded queries and plots (JobActive while it runs)."""
    return jobs.delete(ops, job_id, principal, JobKind.EVALUATE)
