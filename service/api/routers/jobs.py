"""Training jobs (and every job's status): start, list, read, cancel, delete.

Who may cancel or delete a job: the API key that started it, or an admin key (403 for any other
operator); a job started on the server's data directory (``vprloc map train`` without ``--http``)
only an admin key. Any operator may read every job.

A job is a row in the ``jobs`` table; an executor claims it and runs it in a worker process
(:mod:`service.jobs`). Reading a job shows its status, stage, progress (0..1), message, timings,
attempts and the tail of its log. Each route is a use case of :mod:`service.ops.jobs`.
"""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status

from ...db.models import JobKind, JobStatus, utcnow
from ...ops import jobs as job_ops
from ..deps import Ops, Operator
from ..schemas import JobId, JobList, JobOut, Problem, TrainRequest

router = APIRouter(prefix="/jobs", tags=["jobs"], responses={401: {"model": Problem}, 403: {"model": Problem}})


@router.post("/train", status_code=status.HTTP_202_ACCEPTED, response_model=JobOut,
             responses={400: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
             summary="Start training a map version")
def start_training(request: TrainRequest, principal: Operator, ops: Ops) -> JobOut:
    job = job_ops.start_training(ops, request.map, request.version, request.techniques, request.params,
                                 request.seed, request.max_attempts, request.timeout_seconds, principal)
    return JobOut.of(job, utcnow())


@router.get("", response_model=JobList, summary="List jobs, newest first")
def list_jobs(
    _: Operator, ops: Ops,
    kind: JobKind | None = None,
    job_status: Annotated[JobStatus | None, Query(alias="status")] = None,
    map: Annotated[str | None, Query(max_length=64)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> JobList:
    now = utcnow()
    return JobList(jobs=[JobOut.of(j, now) for j in job_ops.list_jobs(ops, kind, job_status, map, limit, offset)])


@router.get("/{job_id}", response_model=JobOut, responses={404: {"model": Problem}}, summary="Read a job")
def read_job(job_id: JobId, _: Operator, ops: Ops) -> JobOut:
    return JobOut.of(job_ops.get(ops, job_id), utcnow())


@router.post("/{job_id}/cancel", status_code=status.HTTP_202_ACCEPTED, response_model=JobOut,
             responses={403: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
             summary="Cancel a job (queued: at once; running: stopped within a few seconds)")
def cancel_job(job_id: JobId, principal: Operator, ops: Ops) -> JobOut:
    return JobOut.of(job_ops.cancel(ops, job_id, principal), utcnow())


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={403: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
               summary="Delete a finished job (an evaluation with its results and files); 409 while it is active")
def delete_job(job_id: JobId, principal: Operator, ops: Ops) -> Response:
    job_ops.delete(ops, job_id, principal)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
