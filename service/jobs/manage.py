"""Deleting what operators made — maps, versions, jobs, evaluations — and refusing what is in use.

One implementation for every front end: the HTTP API's DELETE routes, the dashboard's delete
buttons and the local ``vprloc map delete`` / ``vprloc jobs delete`` (which work on the data
directory without a server). A refusal names what holds the thing and what to do:

- a version (or a map with such a version) a **live robot session** serves: the caller passes
  ``sessions_on(map, version)``, the robots on it (the servers publish theirs to the database,
  :mod:`service.db.live`, so a local delete sees them too);
- a version with a **queued or running job** (a training, or an evaluation against it):
  cancel the job first (``vprloc jobs cancel ID``);
- a version **being trained** by a process outside the queue (the models store's lock);
- a **queued or running job**: cancel it first; a finished one is deleted with its evaluation
  row and its files (uploaded queries, plots) under the data directory.

The deletion order is the store first (files are the truth), then the catalog rows; a crash in
between leaves rows without files, which :func:`service.jobs.catalog.sync_version` and the next
delete tolerate.
"""
from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from ..db.models import Evaluation, Job, JobKind, JobStatus
from ..store.models_store import ModelsStore, VersionConflict
from . import catalog

#: ``sessions_on(map, version)`` -> the robot ids of live sessions on that version.
SessionsOn = Callable[[str, int], Sequence[str]]
ACTIVE = (JobStatus.QUEUED, JobStatus.RUNNING)


class JobNotFound(LookupError):
    """No job (or no evaluation) with that id."""


class JobActive(Exception):
    """The job is queued or running: it must be cancelled (and have stopped) before it is deleted."""


def _no_sessions(_map: str, _version: int) -> Sequence[str]:
    return ()


def active_jobs_on(db: sessionmaker[Session], map_name: str, version: int | None = None) -> list[Job]:
    """Queued or running jobs on the map (on one version of it when ``version`` is given)."""
    with db() as session:
        jobs = list(session.scalars(select(Job).where(Job.status.in_(ACTIVE)).order_by(Job.id)))
    return [j for j in jobs if (j.params or {}).get("map") == map_name
            and (version is None or int((j.params or {}).get("version") or 0) == version)]


def check_version_free(store: ModelsStore, db: sessionmaker[Session], map_name: str, version: int,
                       sessions_on: SessionsOn = _no_sessions, ttl_s: float | None = None) -> None:
    """Raise :class:`VersionConflict` (409) with the reason when the version is in use (``ttl_s``: the
    session TTL the refusal names)."""
    robots = list(sessions_on(map_name, version))
    if robots:
        shown = ", ".join(sorted(robots)[:3]) + (" ..." if len(robots) > 3 else "")
        ttl = f"{ttl_s:g} s" if ttl_s is not None else "session_ttl_s"
        raise VersionConflict(
            f"map '{map_name}' v{version} serves {len(robots)} live session(s) (robot {shown}); "
            f"delete it once they have ended (an idle session ends {ttl} after its last frame: "
            "--session-ttl-s, VPRLOC_SESSION_TTL_S)")
    jobs = active_jobs_on(db, map_name, version)
    if jobs:
        job = jobs[0]
        raise VersionConflict(
            f"map '{map_name}' v{version} has {job.status.value} {job.kind.value} job {job.id}; "
            f"cancel it first (vprloc jobs cancel {job.id})")


def delete_version(store: ModelsStore, db: sessionmaker[Session], map_name: str, version: int,
                   sessions_on: SessionsOn = _no_sessions, ttl_s: float | None = None) -> None:
    """Delete one version (its files, its row; its jobs keep their history) unless it is in use."""
    store.version_info(map_name, version)  # 404 first
    check_version_free(store, db, map_name, version, sessions_on, ttl_s)
    store.delete_version(map_name, version)  # VersionConflict while a process outside the queue trains it
    catalog.delete_version(db, map_name, version)


def delete_map(store: ModelsStore, db: sessionmaker[Session], map_name: str,
               sessions_on: SessionsOn = _no_sessions, ttl_s: float | None = None) -> list[int]:
    """Delete a map and all its versions unless one is in use; returns the versions deleted."""
    versions = [v.version for v in store.versions(map_name)]  # MapNotFound first
    for version in versions:
        check_version_free(store, db, map_name, version, sessions_on, ttl_s)
    store.delete_map(map_name)
    catalog.delete_map(db, map_name)
    return versions


def job_files(job: Job, data_dir: Path) -> list[Path]:
    """The folder a job owns under the data directory: an evaluation's ``evaluations/<token>/``
    (its uploaded queries and its output), never a server-side dataset folder (``query_path``)."""
    out = (job.params or {}).get("output_dir")
    if not out:
        return []
    folder = Path(out).resolve().parent
    return [folder] if folder.parent == Path(data_dir).resolve() / "evaluations" else []


def delete_job(db: sessionmaker[Session], job_id: int, data_dir: Path, kind: JobKind | None = None) -> Job:
    """Delete a finished job, its evaluation row and files; :class:`JobActive` while it is queued or
    running, :class:`JobNotFound` when there is none (of that ``kind``)."""
    with db() as session, session.begin():
        job = session.get(Job, job_id)
        if job is None or (kind is not None and job.kind != kind):
            what = "evaluation" if kind == JobKind.EVALUATE else "job"
            raise JobNotFound(f"no {what} {job_id}")
        if job.status in ACTIVE:
            raise JobActive(f"job {job_id} is {job.status.value}; cancel it first (vprloc jobs cancel {job_id})")
        files = job_files(job, data_dir)
        for row in session.scalars(select(Evaluation).where(Evaluation.job_id == job_id)):
            session.delete(row)
        session.delete(job)
        session.flush()
        session.expunge(job)
    for folder in files:
        shutil.rmtree(folder, ignore_errors=True)
    return job

