"""Jobs: start a training, list, read, cancel and delete jobs (every kind); who may change a job.

Who may cancel or delete a job: the API key that started it, or an admin key (:class:`Forbidden` for
any other operator); a job started on the data directory (no key: ``vprloc map train`` without
``--http``) only an admin key. A caller without a principal (the command line's local mode, on the
data directory itself) may change every job.

A job is a row in the ``jobs`` table; an executor claims it and runs it in a worker process
(:mod:`service.jobs`); :func:`make_executor` gives it the hook that keeps a trained version's row in
step with the store.
"""
from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import select

from ..auth import Principal
from ..db.models import Job, JobKind, JobStatus, Scope
from ..jobs import ExecutorSettings, LocalExecutor, manage
from ..jobs import make_executor as _make_executor
from ..jobs.executor import queue_depth
from ..jobs.manage import JobNotFound
from ..jobs.queue import JobQueue, executor_id
from ..jobs.worker import JobCancelled, Reporter, beat_here
from ..store.models_store import InvalidParameters, VersionInfo
from ..vpr.techniques import check_trainable
from . import versions
from .context import OpsContext
from .errors import Conflict, Forbidden

#: The job parameter recording the API key that started a job (``{"key_id": ..., "prefix": ...}``).
CREATOR_PARAM = "created_by"
ACTIVE = (JobStatus.QUEUED, JobStatus.RUNNING)


def creator_param(principal: Principal | None) -> dict:
    """The job parameter recording who starts a job (nothing for the data directory's own caller)."""
    if principal is None:
        return {}
    return {CREATOR_PARAM: {"key_id": principal.key_id, "prefix": principal.prefix}}


def check_techniques(techniques: Sequence[str], params: dict[str, dict]) -> None:
    """Refuse unknown techniques and parameters out of their bounds, before queueing (nothing is built)."""
    try:
        check_trainable(list(techniques), params)
    except ValueError as err:
        raise InvalidParameters(str(err)) from err


def start_training(ops: OpsContext, map_name: str, version: int | None = None,
                   techniques: Sequence[str] | None = None, params: dict[str, dict] | None = None, seed: int = 0,
                   max_attempts: int | None = None, timeout_s: int | None = None,
                   principal: Principal | None = None) -> Job:
    """Queue the training of a version (the map's newest when ``version`` is None) with ``techniques``
    (default: the context's). Refused: a ready version (immutable), unknown techniques or parameters
    out of bounds, a version that already has a queued or running training."""
    info = versions.latest_or(ops, map_name, version)
    if info.ready:
        raise Conflict(f"map '{info.map}' v{info.version} is already trained (a ready version is immutable); "
                       "upload a new version to train again")
    chosen = list(techniques or ops.default_techniques)
    params = params or {}
    check_techniques(chosen, params)
    version_id = versions.sync(ops.db, info).id
    with ops.db() as session:
        busy = session.scalar(select(Job.id).where(Job.kind == JobKind.TRAIN, Job.map_version_id == version_id,
                                                   Job.status.in_(ACTIVE)))
    if busy is not None:
        raise Conflict(f"map '{info.map}' v{info.version} already has training job {busy}")
    return JobQueue(ops.db).submit(
        JobKind.TRAIN, _training_params(info, chosen, params, seed, principal), map_version_id=version_id,
        max_attempts=max_attempts or ops.max_attempts,
        timeout_seconds=timeout_s or ops.timeout_s,
    )


def _training_params(info: VersionInfo, techniques: list[str], params: dict, seed: int,
                     principal: Principal | None) -> dict[str, Any]:
    return {"map": info.map, "version": info.version, "techniques": techniques, "params": params, "seed": seed,
            **({"extends": info.extends} if info.extends is not None else {}), **creator_param(principal)}


def train_here(ops: OpsContext, map_name: str, version: int | None = None, techniques: Sequence[str] | None = None,
               params: dict[str, dict] | None = None, seed: int = 0,
               progress: Callable[[float, str, str], None] | None = None,
               started: Callable[[Job, VersionInfo], None] | None = None,
               settings: ExecutorSettings | None = None) -> tuple[Job, VersionInfo | None]:
    """Train a version in this process, recorded as a job of it (``vprloc map train`` without a server,
    which ``vprloc jobs list`` shows like a server's): the row is born running, heart-beats from a
    thread, keeps the throttled log tail, and a cancel (``vprloc jobs cancel ID`` from another shell)
    stops it at its next epoch boundary. Refused before anything is recorded: techniques or parameters
    (InvalidParameters), a ready version or one with a queued or running training (:class:`Conflict`).

    ``progress(fraction, stage, message)`` sees the training's progress, ``started(job, info)`` the
    job once recorded. Returns the finished job and the trained version (None when cancelled); a
    failure is raised once the job says ``failed``."""
    chosen = list(techniques or ops.default_techniques)
    params = params or {}
    check_techniques(chosen, params)
    info = versions.latest_or(ops, map_name, version)
    if info.ready:
        raise Conflict(f"map '{info.map}' v{info.version} is already trained (a ready version is immutable); "
                       "create a new version to train again")
    busy = [j for j in manage.active_jobs_on(ops.db, info.map, info.version) if j.kind == JobKind.TRAIN]
    if busy:
        raise Conflict(f"map '{info.map}' v{info.version} already has training job {busy[0].id}")
    version_id = versions.sync(ops.db, info).id
    queue, worker = JobQueue(ops.db), executor_id()
    job = queue.start_here(JobKind.TRAIN, _training_params(info, chosen, params, seed, None), worker,
                           map_version_id=version_id)
    config = settings or ExecutorSettings()
    reporter = Reporter(queue, job.id, worker, config.progress_interval_s)
    reporter.log(f"training map '{info.map}' v{info.version} here ({worker}): {', '.join(chosen)}")
    if started is not None:
        started(job, info)
    stop = threading.Event()
    threading.Thread(target=beat_here, args=(queue, job.id, worker, config.heartbeat_s, reporter, stop),
                     daemon=True).start()

    def report(fraction: float, stage: str, message: str) -> None:
        if progress is not None:
            progress(fraction, stage, message)
        reporter(fraction, stage, message)

    def finish(status: JobStatus, error: str | None, result: dict | None) -> Job:
        stop.set()
        reporter.log(status.value + (f": {error}" if error else ""))
        queue.finish(job.id, worker, status, result=result, error=error, message=error or "done",
                     log_tail=reporter.tail)
        versions.mirror(ops.db, ops.store, info.map, info.version)
        done = queue.get(job.id)
        assert done is not None
        return done

    try:
        trained = ops.store.train_version(info.map, info.version, techniques=chosen, params=params, seed=seed,
                                          progress=report)
    except JobCancelled:
        return finish(JobStatus.CANCELLED, "cancelled on request", None), None
    except BaseException as exc:
        finish(JobStatus.FAILED, str(exc) or type(exc).__name__, None)
        raise
    summary = {"map": trained.map, "version": trained.version, "status": trained.status}
    return finish(JobStatus.SUCCEEDED, None, summary), trained


def submit(ops: OpsContext, kind: JobKind, info, params: dict[str, Any], principal: Principal | None = None) -> Job:
    """Queue a job of ``kind`` on the version ``info`` (its row mirrored first), recording who starts it."""
    if CREATOR_PARAM not in params:
        params = {**params, **creator_param(principal)}
    version_id = versions.sync(ops.db, info).id
    return JobQueue(ops.db).submit(kind, params, map_version_id=version_id, max_attempts=ops.max_attempts,
                                   timeout_seconds=ops.timeout_s)


def list_jobs(ops: OpsContext, kind: JobKind | None = None, status: JobStatus | None = None,
              map_name: str | None = None, limit: int = 50, offset: int = 0) -> list[Job]:
    """Jobs newest first, of one kind, status or map when given."""
    query = select(Job).order_by(Job.created_at.desc(), Job.id.desc())
    if kind is not None:
        query = query.where(Job.kind == kind)
    if status is not None:
        query = query.where(Job.status == status)
    with ops.db() as session:
        if map_name is None:
            return list(session.scalars(query.offset(offset).limit(limit)))
        # the map lives in the JSON params: filtered here, portable across SQLite and PostgreSQL
        return [j for j in session.scalars(query) if (j.params or {}).get("map") == map_name][offset:offset + limit]


def queued(ops: OpsContext) -> int:
    """Jobs waiting for a worker."""
    return queue_depth(ops.db)


def get(ops: OpsContext, job_id: int, kind: JobKind | None = None) -> Job:
    """One job (of that ``kind`` when given); :class:`~service.jobs.manage.JobNotFound` otherwise."""
    job = JobQueue(ops.db).get(job_id)
    if job is None or (kind is not None and job.kind != kind):
        raise JobNotFound(f"no {kind.value + ' ' if kind else ''}job {job_id}")
    return job


def check_may_change(job: Job, principal: Principal | None, what: str) -> None:
    """Only the key that started a job, or an admin key, may cancel or delete it (:class:`Forbidden`);
    a job started on the data directory (no key) only an admin key."""
    if principal is None or principal.allows(Scope.ADMIN):
        return
    creator = (job.params or {}).get(CREATOR_PARAM)
    if isinstance(creator, dict) and creator.get("key_id") == principal.key_id:
        return
    started = f"key {creator.get('prefix') or '-'}" if isinstance(creator, dict) else "the server's data directory"
    raise Forbidden(f"job {job.id} was started by {started}: only that key or an admin key may {what} it")


def cancel(ops: OpsContext, job_id: int, principal: Principal | None = None) -> Job:
    """Cancel a job: a queued one at once, a running one stops at its next epoch boundary.
    :class:`Conflict` when it has already ended."""
    job = get(ops, job_id)
    check_may_change(job, principal, "cancel")
    if job.status not in ACTIVE:
        raise Conflict(f"job {job_id} has already {job.status.value}")
    updated = JobQueue(ops.db).cancel(job_id)
    assert updated is not None
    return updated


def delete(ops: OpsContext, job_id: int, principal: Principal | None = None, kind: JobKind | None = None) -> Job:
    """Delete a finished job (an evaluation with its results and files); JobActive while it is queued
    or running."""
    check_may_change(get(ops, job_id, kind), principal, "delete")
    return manage.delete_job(ops.db, job_id, ops.data_dir, kind=kind)


def make_executor(database_url: str, data_dir: str | os.PathLike[str], settings: ExecutorSettings | None = None,
                  on_finished: Callable[[Job], None] | None = None) -> LocalExecutor:
    """The executor the settings ask for (:func:`service.jobs.make_executor`), keeping each trained
    version's row in step with the store (:func:`service.ops.versions.mirror`)."""
    return _make_executor(database_url, data_dir, settings, on_finished, mirror=versions.mirror)
