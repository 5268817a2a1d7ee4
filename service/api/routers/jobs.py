"""Training jobs (and every job's status): start, list, read, cancel, delete.

Who may cancel or delete a job: the API key that started it, or an admin key (403 for any other
operator); a job started on the server's data directory (``vprloc map train`` without ``--http``)
only an admin key. Any operator may read every job.

A job is a row in the ``jobs`` table; an executor claims it and runs it in a worker process
(:mod:`service.jobs`). Reading a job shows its status, stage, progress (0..1), message, timings,
attempts and the tail of its log.
"""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response, status
from sqlalchemy import select

from ...auth import Principal
from ...db.models import Job, JobKind, JobStatus, Scope, utcnow
from ...jobs import catalog, manage
from ...jobs.queue import JobQueue
from ...store.models_store import InvalidParameters
from ...vpr.techniques import check_trainable
from ..deps import DB, Ctx, Operator
from ..schemas import CREATOR_PARAM, JobList, JobOut, Problem, TrainRequest

router = APIRouter(prefix="/jobs", tags=["jobs"], responses={401: {"model": Problem}, 403: {"model": Problem}})

JobId = Annotated[int, Path(ge=1, le=2**31 - 1)]
ACTIVE = (JobStatus.QUEUED, JobStatus.RUNNING)


def check_techniques(techniques: list[str], params: dict[str, dict]) -> None:
    """Refuse unknown techniques and parameters out of their bounds, before queueing (nothing is built)."""
    try:
        check_trainable(techniques, params)
    except ValueError as err:
        raise InvalidParameters(str(err)) from err


def creator_param(principal: Principal) -> dict:
    """The job parameter recording who starts a job (:data:`~service.api.schemas.CREATOR_PARAM`)."""
    return {CREATOR_PARAM: {"key_id": principal.key_id, "prefix": principal.prefix}}


def check_may_change(job: Job, principal: Principal, what: str) -> None:
    """Only the key that started a job, or an admin key, may cancel or delete it (403 otherwise); a job
    started on the data directory (no key) only an admin key."""
    if principal.allows(Scope.ADMIN):
        return
    creator = (job.params or {}).get(CREATOR_PARAM)
    if isinstance(creator, dict) and creator.get("key_id") == principal.key_id:
        return
    started = f"key {creator.get('prefix') or '-'}" if isinstance(creator, dict) else "the server's data directory"
    raise HTTPException(status.HTTP_403_FORBIDDEN,
                        f"job {job.id} was started by {started}: only that key or an admin key may {what} it")


def get_job(db, job_id: int, kind: JobKind | None = None) -> Job:
    job = db.get(Job, job_id)
    if job is None or (kind is not None and job.kind != kind):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no {kind.value + ' ' if kind else ''}job {job_id}")
    return job


@router.post("/train", status_code=status.HTTP_202_ACCEPTED, response_model=JobOut,
             responses={400: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
             summary="Start training a map version")
def start_training(request: TrainRequest, principal: Operator, db: DB, ctx: Ctx) -> JobOut:
    versions = ctx.store.versions(request.map)
    info = versions[-1] if request.version is None else ctx.store.version_info(request.map, request.version)
    if info.ready:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"map '{info.map}' v{info.version} is already trained (a ready version is immutable); "
                            "upload a new version to train again")
    techniques = list(request.techniques or ctx.settings.default_techniques)
    check_techniques(techniques, request.params)
    version_id = catalog.sync_version(ctx.db, info).id
    busy = db.scalar(select(Job.id).where(Job.kind == JobKind.TRAIN, Job.map_version_id == version_id,
                                          Job.status.in_(ACTIVE)))
    if busy is not None:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"map '{info.map}' v{info.version} already has training job {busy}")
    job = JobQueue(ctx.db).submit(
        JobKind.TRAIN,
        {"map": info.map, "version": info.version, "techniques": techniques, "params": request.params,
         "seed": request.seed, **({"extends": info.extends} if info.extends is not None else {}),
         **creator_param(principal)},
        map_version_id=version_id,
        max_attempts=request.max_attempts or ctx.executor_settings.max_attempts,
        timeout_seconds=request.timeout_seconds or ctx.executor_settings.default_timeout_s,
    )
    return JobOut.of(job, utcnow())


@router.get("", response_model=JobList, summary="List jobs, newest first")
def list_jobs(
    _: Operator, db: DB,
    kind: JobKind | None = None,
    job_status: Annotated[JobStatus | None, Query(alias="status")] = None,
    map: Annotated[str | None, Query(max_length=64)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> JobList:
    query = select(Job).order_by(Job.created_at.desc(), Job.id.desc())
    if kind is not None:
        query = query.where(Job.kind == kind)
    if job_status is not None:
        query = query.where(Job.status == job_status)
    if map is None:
        jobs = list(db.scalars(query.offset(offset).limit(limit)))
    else:  # the map lives in the JSON params: filtered here, portable across SQLite and PostgreSQL
        jobs = [j for j in db.scalars(query) if (j.params or {}).get("map") == map][offset:offset + limit]
    now = utcnow()
    return JobList(jobs=[JobOut.of(j, now) for j in jobs])


@router.get("/{job_id}", response_model=JobOut, responses={404: {"model": Problem}}, summary="Read a job")
def read_job(job_id: JobId, _: Operator, db: DB) -> JobOut:
    return JobOut.of(get_job(db, job_id), utcnow())


@router.post("/{job_id}/cancel", status_code=status.HTTP_202_ACCEPTED, response_model=JobOut,
             responses={403: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
             summary="Cancel a job (queued: at once; running: stopped within a few seconds)")
def cancel_job(job_id: JobId, principal: Operator, db: DB, ctx: Ctx) -> JobOut:
    job = get_job(db, job_id)
    check_may_change(job, principal, "cancel")
    if job.status not in ACTIVE:
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} has already {job.status.value}")
    updated = JobQueue(ctx.db).cancel(job_id)
    assert updated is not None
    return JobOut.of(updated, utcnow())


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={403: {"model": Problem}, 404: {"model": Problem}, 409: {"model": Problem}},
               summary="Delete a finished job (an evaluation with its results and files); 409 while it is active")
def delete_job(job_id: JobId, principal: Operator, db: DB, ctx: Ctx) -> Response:
    check_may_change(get_job(db, job_id), principal, "delete")
    manage.delete_job(ctx.db, job_id, ctx.data_dir)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
