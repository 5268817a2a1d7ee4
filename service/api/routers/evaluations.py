"""Evaluation jobs: a query traversal plus ground truth against a map version, every method side by side.

The queries are uploaded (image parts or a zip, validated like a map upload) or, for admins only,
named by a server-side folder (``query_path``) under one of the allowed dataset roots
(``VPRLOC_DATASET_ROOTS``; none by default, so ``query_path`` is refused unless an operator allows
folders). Everything is checked when the evaluation is submitted, before anything is stored or
built: the methods' syntax and their parameters against the map's size, the technique parameters
against their bounds, the queries, the ground truth. The ground truth is a tolerance (aligned
traversals, query q matches references q-K..q+K) or a JSON file ``{"query_to_reference": [...]}``.
Methods are everything ``vprloc eval`` accepts. The results are ``vprloc eval``'s JSON document,
plus the PR-curve and selection-pattern PNGs.
"""
from __future__ import annotations

import json
import secrets
from collections.abc import Collection, Sequence
from pathlib import Path as FilePath
from typing import Annotated, Literal

from fastapi import (
    APIRouter,
    File,
    Form,
    HTTPException,
    Query,
    Request,
    Response,
    UploadFile,
    status,
)
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy import select

from ...db.models import Evaluation, Job, JobKind, Scope, utcnow
from ...jobs import catalog, manage, tasks
from ...jobs.queue import JobQueue
from ...vpr.datasets import list_images
from ...vpr.evaluation import techniques_of
from ...vpr.metrics import GroundTruth
from ...vpr.poses import check_comparable
from ...vpr.position_error import GROUND_TRUTH_RADIUS_M
from ...vpr.sequence.spec import check as check_method
from ...vpr.sequence.spec import parse as parse_method
from ...vpr.sequence.spec import split_methods
from ...vpr.techniques import technique_class, trainable_names
from ..deps import DB, Ctx, Operator
from ..schemas import CREATOR_PARAM, MAP_NAME, EvaluationList, EvaluationOut, JobOut, Problem
from ..uploads import PRINCIPAL_STATE, UploadRejected, collect_images, read_uploaded_recording, save_recording
from .jobs import JobId, check_may_change, creator_param, get_job
from .maps import read_parts

router = APIRouter(prefix="/evaluations", tags=["evaluations"],
                   responses={401: {"model": Problem}, 403: {"model": Problem}})

#: Largest ground-truth JSON accepted.
MAX_GROUND_TRUTH_BYTES = 64 << 20
PLOTS = {"pr": tasks.PR_PLOT, "selection": tasks.SELECTION_PLOT}


def parse_methods(text: str, n_places: int | None = None) -> list[str]:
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
        raise UploadRejected(400, f"methods: {err}") from err
    live = trainable_names()
    unknown = [t for t in needed if t not in live]
    if unknown:
        raise UploadRejected(400, f"methods: unknown technique(s) {', '.join(unknown)}; live techniques are "
                                  f"{', '.join(live)}")
    return methods


def parse_technique_params(text: str | None, methods: list[str], trained: Collection[str], version: int) -> dict:
    """``technique_params`` as ``{technique: {parameter: value}}``, checked without building anything:
    each technique must be one the methods use and not trained in the version (a trained technique is
    evaluated from its model file, as robots use it), and its parameters known and in their bounds
    (:meth:`service.vpr.techniques.Technique.check_params`)."""
    if not text:
        return {}
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise UploadRejected(400, f"technique_params: not valid JSON ({err})") from err
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise UploadRejected(400, "technique_params: expected {technique: {parameter: value}}")
    needed = techniques_of(methods)
    for name, params in doc.items():
        if name not in needed:
            raise UploadRejected(400, f"technique_params: {str(name)[:64]!r} is not used by the methods "
                                      f"({', '.join(needed)})")
        if name in trained:
            raise UploadRejected(400, f"technique_params: {name} is trained in v{version} and evaluated from its "
                                      "model file; parameters apply only to techniques fitted for the evaluation")
        try:
            technique_class(name).check_params(params)
        except ValueError as err:
            raise UploadRejected(400, f"technique_params: {err}") from err
    return doc


def dataset_folder(query_path: str, roots: Sequence[FilePath]) -> tuple[FilePath, int]:
    """The server-side query folder an admin named, and its number of images; 400 unless it is an
    existing folder of images under one of the allowed dataset roots (``VPRLOC_DATASET_ROOTS``),
    symbolic links resolved first (a link cannot lead out of the roots)."""
    if not roots:
        raise UploadRejected(400, "query_path is disabled on this server: no dataset roots are configured "
                                  "(VPRLOC_DATASET_ROOTS / vprloc serve --dataset-root); upload the queries instead")
    folder = FilePath(query_path)
    if not folder.is_absolute():
        raise UploadRejected(400, f"query_path {query_path!r} is not an absolute path")
    try:
        real = folder.resolve(strict=True)
    except (OSError, RuntimeError):
        real = None
    allowed = [root.resolve() for root in roots]
    if real is None or not any(real == root or root in real.parents for root in allowed):
        raise UploadRejected(400, "query_path is not a folder under the server's dataset roots")
    try:
        n_queries = len(list_images(real))
    except (OSError, ValueError) as err:
        raise UploadRejected(400, f"query_path is not a folder of images ({type(err).__name__})") from err
    return real, n_queries


def parse_ground_truth(data: bytes | None, tolerance: int | None, n_queries: int, n_references: int) -> dict | None:
    """The ground truth as job parameters; 400 when it does not fit the queries and the map."""
    if data is not None and tolerance is not None:
        raise UploadRejected(400, "give either tolerance or a ground_truth file, not both")
    try:
        if data is None:
            GroundTruth.from_tolerance(n_queries, n_references, 1 if tolerance is None else tolerance)
            return None
        if len(data) > MAX_GROUND_TRUTH_BYTES:
            raise UploadRejected(413, f"ground_truth is {len(data)} bytes; the limit is {MAX_GROUND_TRUTH_BYTES}")
        doc = json.loads(data)
        if not isinstance(doc, dict):
            raise ValueError('expected a JSON object {"query_to_reference": [[...], ...]}')
        gt = GroundTruth.from_json(doc, n_references=n_references)
        gt.validate(n_queries, n_references)
        return doc
    except (ValueError, TypeError, KeyError) as err:
        raise UploadRejected(400, f"ground truth: {err}") from err


def save_queries(root: FilePath, images: list[tuple[str, bytes]]) -> FilePath:
    """Write validated query images in route order as ``000000<ext>`` ... under ``root/queries``."""
    folder = root / "queries"
    folder.mkdir(parents=True)
    digits = max(6, len(str(len(images))))
    for i, (name, data) in enumerate(images):
        (folder / f"{i:0{digits}d}{FilePath(name).suffix.lower()}").write_bytes(data)
    return folder


def evaluation_out(request: Request, db, job: Job) -> EvaluationOut:
    row = db.scalars(select(Evaluation).where(Evaluation.job_id == job.id)).first()
    plots = (job.result or {}).get("plots", [])
    urls = {key: str(request.url_for("evaluation_plot", job_id=job.id, plot=key))
            for key, filename in PLOTS.items() if filename in plots}
    return EvaluationOut(job=JobOut.of(job, utcnow()), results=row.results if row else None, plots=urls)


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=EvaluationOut,
             responses={400: {"model": Problem}, 404: {"model": Problem}, 413: {"model": Problem}},
             summary="Start an evaluation of methods on a query traversal against a map version")
async def start_evaluation(
    request: Request,
    principal: Operator,
    ctx: Ctx,
    map: Annotated[str, Form(pattern=MAP_NAME)],
    methods: Annotated[str, Form(max_length=2000, description="as vprloc eval --methods, e.g. hog,sic(hog)")],
    version: Annotated[int | None, Form(ge=1, le=2**31 - 1, description="default: the newest version")] = None,
    files: Annotated[list[UploadFile] | None, File(description="query images")] = None,
    archive: Annotated[UploadFile | None, File(description="a zip of query images")] = None,
    query_path: Annotated[str | None, Form(max_length=4096, description="admins: a server-side folder")] = None,
    tolerance: Annotated[int | None, Form(ge=0, le=10_000)] = None,
    ground_truth: Annotated[UploadFile | None, File(description='JSON {"query_to_reference": [[...]]}')] = None,
    seed: Annotated[int, Form(ge=0, le=2**31 - 1)] = 0,
    technique_params: Annotated[str | None, Form(max_length=20_000, description="JSON {technique: {...}}")] = None,
    recording: Annotated[list[UploadFile] | None, File(description="the queries as a recording file, or a ROS 2 "
                                                                   "bag folder's files")] = None,
    image_topic: Annotated[str | None, Form(max_length=256, description="the recording's camera topic")] = None,
    pose_topic: Annotated[str | None, Form(max_length=256, description="the recording's pose topic: the "
                                           "queries' poses, for the position error in metres")] = None,
    every: Annotated[str | None, Form(max_length=32, description="keep a query frame every 0.5s / 2m")] = None,
    ground_truth_radius_m: Annotated[float | None, Form(gt=0, le=1e6, description="with poses: the correct "
                                                        "places are those within this many metres")] = None,
) -> EvaluationOut:
    parse_methods(methods)  # the syntax first: a bad method is 400 whatever the map
    versions = ctx.store.versions(map)
    info = versions[-1] if version is None else ctx.store.version_info(map, version)
    method_list = parse_methods(methods, info.n_places)
    trained = info.techniques if info.ready else {}
    params_doc = parse_technique_params(technique_params, method_list, trained, info.version)
    parts = await read_parts(files)
    archive_bytes = await archive.read() if archive is not None else None
    gt_bytes = await ground_truth.read() if ground_truth is not None else None
    job_dir = FilePath(ctx.data_dir).resolve() / "evaluations" / secrets.token_hex(8)
    if recording:
        if parts or archive_bytes is not None or query_path is not None:
            raise UploadRejected(400, "give the queries either as images, as query_path or as a recording")
        if not image_topic:
            raise UploadRejected(400, "a recording needs its image_topic")
        rec_parts = await read_parts(recording)
        return await _start_recorded(request, ctx, info, method_list, params_doc, seed, job_dir, rec_parts,
                                     image_topic, pose_topic, every or None, tolerance, gt_bytes, ground_truth_radius_m,
                                     principal.key_id)
    if image_topic or pose_topic or every or ground_truth_radius_m is not None:
        raise UploadRejected(400, "image_topic, pose_topic, every and ground_truth_radius_m apply to recorded queries")
    if query_path is not None:
        if not principal.allows(Scope.ADMIN):
            raise HTTPException(status.HTTP_403_FORBIDDEN, "query_path (a server-side folder) needs an admin key")
        if parts or archive_bytes is not None:
            raise UploadRejected(400, "give either uploaded queries or query_path, not both")
        folder, n_queries = dataset_folder(query_path, ctx.settings.dataset_roots)
        images = None
    else:
        images = await run_in_threadpool(collect_images, parts, archive_bytes, ctx.upload_limits, "query upload",
                                         ctx.decoders, principal.key_id)
        n_queries = len(images)
    gt_doc = parse_ground_truth(gt_bytes, tolerance, n_queries, info.n_places)  # before anything is stored
    if images is None:
        queries_dir, label = folder, str(folder)
    else:
        queries_dir = await run_in_threadpool(save_queries, job_dir, images)
        label = f"upload of {n_queries} images"
    params = {
        "map": info.map, "version": info.version, "methods": method_list, "seed": seed,
        "queries_dir": str(queries_dir), "query_label": label, "output_dir": str(job_dir / "out"),
        "tolerance": None if gt_doc is not None else (1 if tolerance is None else tolerance),
        "ground_truth": gt_doc, "technique_params": params_doc, **creator_param(principal),
    }
    return _submit(request, ctx, info, params)


def _submit(request: Request, ctx, info, params: dict) -> EvaluationOut:
    """Queue the evaluation job of ``params`` on the map version ``info``, recording who starts it."""
    principal = getattr(request.state, PRINCIPAL_STATE, None)
    if principal is not None and CREATOR_PARAM not in params:
        params = {**params, **creator_param(principal)}
    version_id = catalog.sync_version(ctx.db, info).id
    job = JobQueue(ctx.db).submit(JobKind.EVALUATE, params, map_version_id=version_id,
                                  max_attempts=ctx.executor_settings.max_attempts,
                                  timeout_seconds=ctx.executor_settings.default_timeout_s)
    with ctx.db() as db:
        return evaluation_out(request, db, job)


async def _start_recorded(request: Request, ctx, info, method_list: list[str], params_doc: dict, seed: int,
                          job_dir: FilePath, parts: list[tuple[str, bytes]], image_topic: str, pose_topic: str | None,
                          every: str | None, tolerance: int | None, gt_bytes: bytes | None,
                          radius_m: float | None, key=None) -> EvaluationOut:
    """An evaluation whose queries are an uploaded recording: kept in the job's folder and read once
    here (every message checked, as a map upload's), so a bad one is refused before the job exists;
    the job reads it again (``query_recording``)."""
    try:
        path = await run_in_threadpool(save_recording, parts, job_dir / "recording", ctx.upload_limits)
        traversal = await run_in_threadpool(read_uploaded_recording, path, image_topic, pose_topic, every,
                                            ctx.upload_limits, ctx.settings.max_frame_bytes, ctx.decoders, key)
        n_queries = len(traversal)
        if radius_m is not None or (tolerance is None and gt_bytes is None and traversal.poses is not None):
            if gt_bytes is not None or tolerance is not None:
                raise UploadRejected(400, "give one ground truth: tolerance, ground_truth or ground_truth_radius_m")
            if traversal.poses is None or not info.has_poses:
                raise UploadRejected(400, "ground_truth_radius_m needs the queries' poses (pose_topic) and a map "
                                          "version whose places have poses")
            gt_doc, radius = None, (radius_m if radius_m is not None else GROUND_TRUTH_RADIUS_M)
        else:
            gt_doc, radius = parse_ground_truth(gt_bytes, tolerance, n_queries, info.n_places), None
        if traversal.poses is not None and info.has_poses:
            check_comparable(ctx.store.place_poses(info.map, info.version), traversal.poses, "the map's places",
                             "the queries")
    except BaseException:
        import shutil

        shutil.rmtree(job_dir, ignore_errors=True)  # nothing kept of a refused upload
        raise
    params = {
        "map": info.map, "version": info.version, "methods": method_list, "seed": seed,
        "query_recording": {"path": str(path), "image_topic": image_topic, "pose_topic": pose_topic, "every": every,
                            "max_pixels": ctx.upload_limits.max_image_pixels,
                            "max_bytes": ctx.settings.max_frame_bytes},
        "query_label": f"{traversal.source} ({traversal.format}), {image_topic}: {n_queries} frames",
        "output_dir": str(job_dir / "out"),
        "tolerance": None if gt_doc is not None or radius is not None else (1 if tolerance is None else tolerance),
        "ground_truth": gt_doc, "ground_truth_radius_m": radius, "technique_params": params_doc,
    }
    return _submit(request, ctx, info, params)


@router.get("", response_model=EvaluationList, summary="List evaluation jobs, newest first")
def list_evaluations(_: Operator, db: DB, limit: Annotated[int, Query(ge=1, le=500)] = 50,
                     offset: Annotated[int, Query(ge=0, le=2**31)] = 0) -> EvaluationList:
    jobs = db.scalars(select(Job).where(Job.kind == JobKind.EVALUATE)
                      .order_by(Job.created_at.desc(), Job.id.desc()).offset(offset).limit(limit))
    now = utcnow()
    return EvaluationList(evaluations=[JobOut.of(j, now) for j in jobs])


@router.get("/{job_id}", response_model=EvaluationOut, responses={404: {"model": Problem}},
            summary="Read an evaluation: its job and, once done, the results")
def read_evaluation(job_id: JobId, request: Request, _: Operator, db: DB) -> EvaluationOut:
    return evaluation_out(request, db, get_job(db, job_id, JobKind.EVALUATE))


@router.get("/{job_id}/plots/{plot}", name="evaluation_plot", response_class=FileResponse,
            responses={404: {"model": Problem}, 200: {"content": {"image/png": {}}}},
            summary="Download a plot of a finished evaluation (pr: PR curves, selection: techniques chosen)")
def evaluation_plot(job_id: JobId, plot: Literal["pr", "selection"], _: Operator, db: DB) -> FileResponse:
    job = get_job(db, job_id, JobKind.EVALUATE)
    filename = PLOTS[plot]
    if filename not in (job.result or {}).get("plots", []):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"evaluation {job_id} has no {plot} plot "
                                                       f"(status {job.status.value})")
    return FileResponse(FilePath(job.params["output_dir"]) / filename, media_type="image/png")


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={404: {"model": Problem}, 409: {"model": Problem}},
               summary="Delete a finished evaluation: its job, results, uploaded queries and plots; 409 while it runs")
def delete_evaluation(job_id: JobId, principal: Operator, db: DB, ctx: Ctx) -> Response:
    check_may_change(get_job(db, job_id, JobKind.EVALUATE), principal, "delete")
    manage.delete_job(ctx.db, job_id, ctx.data_dir, kind=JobKind.EVALUATE)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
