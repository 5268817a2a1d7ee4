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

import secrets
from pathlib import Path as FilePath
from typing import Annotated, Literal

from fastapi import (
    APIRouter,
    File,
    Form,
    Query,
    Request,
    Response,
    UploadFile,
    status,
)
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from ...auth import Principal
from ...db.models import Job, Scope, utcnow
from ...ops import OpsContext
from ...ops import evaluations as evaluation_ops
from ...ops import versions as version_ops
from ...ops.errors import Forbidden
from ...store.models_store import VersionInfo
from ...vpr.poses import check_comparable
from ...vpr.position_error import GROUND_TRUTH_RADIUS_M
from ..deps import Ctx, Operator, Ops
from ..schemas import MAP_NAME, EvaluationList, EvaluationOut, JobId, JobOut, Problem
from ..uploads import UploadRejected, collect_images, read_parts, read_uploaded_recording, save_recording

router = APIRouter(prefix="/evaluations", tags=["evaluations"],
                   responses={401: {"model": Problem}, 403: {"model": Problem}})


def evaluation_out(request: Request, ops: OpsContext, job: Job) -> EvaluationOut:
    plots = (job.result or {}).get("plots", [])
    urls = {key: str(request.url_for("evaluation_plot", job_id=job.id, plot=key))
            for key, filename in evaluation_ops.PLOTS.items() if filename in plots}
    return EvaluationOut(job=JobOut.of(job, utcnow()), results=evaluation_ops.results(ops, job.id), plots=urls)


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=EvaluationOut,
             responses={400: {"model": Problem}, 404: {"model": Problem}, 413: {"model": Problem}},
             summary="Start an evaluation of methods on a query traversal against a map version")
async def start_evaluation(
    request: Request,
    principal: Operator,
    ctx: Ctx,
    ops: Ops,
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
    evaluation_ops.check_methods(methods)  # the syntax first: a bad method is 400 whatever the map
    info = version_ops.latest_or(ops, map, version)
    method_list = evaluation_ops.check_methods(methods, info.n_places)
    trained = info.techniques if info.ready else {}
    params_doc = evaluation_ops.check_technique_params(technique_params, method_list, trained, info.version)
    parts = await read_parts(files)
    archive_bytes = await archive.read() if archive is not None else None
    gt_bytes = await ground_truth.read() if ground_truth is not None else None
    job_dir = FilePath(ops.data_dir).resolve() / "evaluations" / secrets.token_hex(8)
    if recording:
        if parts or archive_bytes is not None or query_path is not None:
            raise UploadRejected(400, "give the queries either as images, as query_path or as a recording")
        if not image_topic:
            raise UploadRejected(400, "a recording needs its image_topic")
        rec_parts = await read_parts(recording)
        return await _start_recorded(request, ctx, ops, principal, info, method_list, params_doc, seed, job_dir,
                                     rec_parts, image_topic, pose_topic, every or None, tolerance, gt_bytes,
                                     ground_truth_radius_m)
    if image_topic or pose_topic or every or ground_truth_radius_m is not None:
        raise UploadRejected(400, "image_topic, pose_topic, every and ground_truth_radius_m apply to recorded queries")
    if query_path is not None:
        if not principal.allows(Scope.ADMIN):
            raise Forbidden("query_path (a server-side folder) needs an admin key")
        if parts or archive_bytes is not None:
            raise UploadRejected(400, "give either uploaded queries or query_path, not both")
        folder, n_queries = evaluation_ops.dataset_folder(query_path, ctx.settings.dataset_roots)
        images = None
    else:
        images = await run_in_threadpool(collect_images, parts, archive_bytes, ctx.upload_limits, "query upload",
                                         ctx.decoders, principal.key_id)
        n_queries = len(images)
    gt_doc = evaluation_ops.check_ground_truth(gt_bytes, tolerance, n_queries, info.n_places)  # before storing
    if images is None:
        queries_dir, label = folder, str(folder)
    else:
        queries_dir = await run_in_threadpool(evaluation_ops.save_queries, job_dir, images)
        label = f"upload of {n_queries} images"
    params = {
        "map": info.map, "version": info.version, "methods": method_list, "seed": seed,
        "queries_dir": str(queries_dir), "query_label": label, "output_dir": str(job_dir / "out"),
        "tolerance": None if gt_doc is not None else (1 if tolerance is None else tolerance),
        "ground_truth": gt_doc, "technique_params": params_doc,
    }
    return evaluation_out(request, ops, evaluation_ops.submit(ops, info, params, principal))


async def _start_recorded(request: Request, ctx, ops: OpsContext, principal: Principal, info: VersionInfo,
                          method_list: list[str], params_doc: dict, seed: int, job_dir: FilePath,
                          parts: list[tuple[str, bytes]], image_topic: str, pose_topic: str | None,
                          every: str | None, tolerance: int | None, gt_bytes: bytes | None,
                          radius_m: float | None) -> EvaluationOut:
    """An evaluation whose queries are an uploaded recording: kept in the job's folder and read once
    here (every message checked, as a map upload's), so a bad one is refused before the job exists;
    the job reads it again (``query_recording``)."""
    try:
        path = await run_in_threadpool(save_recording, parts, job_dir / "recording", ctx.upload_limits)
        traversal = await run_in_threadpool(read_uploaded_recording, path, image_topic, pose_topic, every,
                                            ctx.upload_limits, ctx.settings.max_frame_bytes, ctx.decoders,
                                            principal.key_id)
        n_queries = len(traversal)
        if radius_m is not None or (tolerance is None and gt_bytes is None and traversal.poses is not None):
            if gt_bytes is not None or tolerance is not None:
                raise UploadRejected(400, "give one ground truth: tolerance, ground_truth or ground_truth_radius_m")
            if traversal.poses is None or not info.has_poses:
                raise UploadRejected(400, "ground_truth_radius_m needs the queries' poses (pose_topic) and a map "
                                          "version whose places have poses")
            gt_doc, radius = None, (radius_m if radius_m is not None else GROUND_TRUTH_RADIUS_M)
        else:
            gt_doc, radius = evaluation_ops.check_ground_truth(gt_bytes, tolerance, n_queries, info.n_places), None
        if traversal.poses is not None and info.has_poses:
            check_comparable(version_ops.poses(ops, info.map, info.version), traversal.poses, "the map's places",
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
    return evaluation_out(request, ops, evaluation_ops.submit(ops, info, params, principal))


@router.get("", response_model=EvaluationList, summary="List evaluation jobs, newest first")
def list_evaluations(_: Operator, ops: Ops, limit: Annotated[int, Query(ge=1, le=500)] = 50,
                     offset: Annotated[int, Query(ge=0, le=2**31)] = 0) -> EvaluationList:
    now = utcnow()
    return EvaluationList(evaluations=[JobOut.of(j, now) for j in evaluation_ops.list_evaluations(ops, limit, offset)])


@router.get("/{job_id}", response_model=EvaluationOut, responses={404: {"model": Problem}},
            summary="Read an evaluation: its job and, once done, the results")
def read_evaluation(job_id: JobId, request: Request, _: Operator, ops: Ops) -> EvaluationOut:
    return evaluation_out(request, ops, evaluation_ops.get(ops, job_id))


@router.get("/{job_id}/plots/{plot}", name="evaluation_plot", response_class=FileResponse,
            responses={404: {"model": Problem}, 200: {"content": {"image/png": {}}}},
            summary="Download a plot of a finished evaluation (pr: PR curves, selection: techniques chosen)")
def evaluation_plot(job_id: JobId, plot: Literal["pr", "selection"], _: Operator, ops: Ops) -> FileResponse:
    return FileResponse(evaluation_ops.plot_path(evaluation_ops.get(ops, job_id), plot), media_type="image/png")


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={404: {"model": Problem}, 409: {"model": Problem}},
               summary="Delete a finished evaluation: its job, results, uploaded queries and plots; 409 while it runs")
def delete_evaluation(job_id: JobId, principal: Operator, ops: Ops) -> Response:
    evaluation_ops.delete(ops, job_id, principal)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
