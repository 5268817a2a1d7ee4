"""The jobs table as a queue: submit, claim, heartbeat, progress, finish, cancel, recover.

The table is the truth: every state change is one conditional ``UPDATE`` whose ``WHERE`` clause
states what the writer believes (``status = 'running' AND worker_id = :me``), so two executors,
a worker and the API never overwrite each other's decisions:

* **claim** — one statement takes the oldest queued job: ``UPDATE jobs ... WHERE id = (SELECT id
  ... WHERE status = 'queued' ORDER BY created_at, id LIMIT 1 [FOR UPDATE SKIP LOCKED]) AND
  status = 'queued' RETURNING id``. SQLite serialises writers, so the sub-select and the update
  happen under one write lock; PostgreSQL's ``SKIP LOCKED`` lets concurrent claimers pass over a
  row another transaction is taking, and the repeated ``status = 'queued'`` makes the second one
  claim nothing rather than the same job.
* **fencing** — a worker's heartbeat, progress and finish only apply while the row still names it
  (``worker_id``) and is ``running``. A worker that was presumed dead and recovered finds its
  writes refused and stops.
* **recovery** — a running job whose heartbeat is older than ``stale_s`` (or whose worker process
  is known dead) goes back to ``queued`` while ``attempts < max_attempts``, else to ``failed``;
  a cancel request turns it ``cancelled``. Never left ``running``.
"""
from __future__ import annotations

import os
import socket
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Engine, and_, select, update
from sqlalchemy.orm import Session, sessionmaker

from ..db.models import Job, JobKind, JobStatus, utcnow

#: Characters of the log tail kept in the row.
LOG_TAIL_CHARS = 8000
FINISHED = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


def executor_id(pid: int | None = None) -> str:
    """``host:pid`` of an executor (the process that claims jobs and supervises their workers)."""
    return f"{socket.gethostname()}:{os.getpid() if pid is None else pid}"


def worker_id_of(executor: str, child_pid: int) -> str:
    """The ``worker_id`` a job row carries while a worker process runs it: ``host:pid/child``."""
    return f"{executor}/{child_pid}"


def pids_of(worker_id: str | None) -> tuple[str, int | None, int | None]:
    """(host, executor pid, worker pid) parsed from a ``worker_id``; None where absent."""
    if not worker_id or ":" not in worker_id:
        return "", None, None
    host, _, rest = worker_id.rpartition(":")
    executor, _, child = rest.partition("/")
    try:
        return host, int(executor), int(child) if child else None
    except ValueError:
        return host, None, None


def pid_alive(pid: int) -> bool:
    """Whether a process of this pid exists on this host (zombies count as dead)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


@dataclass(frozen=True)
class Recovered:
    """One job taken back from a dead or silent worker."""

    job_id: int
    status: JobStatus
    reason: str


class JobQueue:
    """Queue operations over a session factory; thread-safe, one short transaction per call."""

    def __init__(self, sessions: sessionmaker[Session]) -> None:
        self._sessions = sessions

    @property
    def engine(self) -> Engine:
        bind = self._sessions.kw["bind"]
        assert isinstance(bind, Engine)
        return bind

    # -- submitting and reading ---------------------------------------------------------------
    def submit(
        self,
        kind: JobKind,
        params: dict[str, Any],
        map_version_id: int | None = None,
        max_attempts: int = 3,
        timeout_seconds: int | None = None,
    ) -> Job:
        """Queue a new job and return its row."""
        job = Job(kind=kind, params=params, map_version_id=map_version_id, max_attempts=max_attempts,
                  timeout_seconds=timeout_seconds, status=JobStatus.QUEUED, created_at=utcnow())
        with self._sessions() as session, session.begin():
            session.add(job)
        return job

    def start_here(self, kind: JobKind, params: dict[str, Any], worker: str, map_version_id: int | None = None) -> Job:
        """Record a job the calling process runs itself (``vprloc map train`` without a server): the row is
        born running, owned by ``worker`` (``host:pid``), with one attempt, so no executor claims it and a
        dead caller's job is failed by recovery instead of being run again."""
        now = utcnow()
        job = Job(kind=kind, params=params, map_version_id=map_version_id, max_attempts=1, status=JobStatus.RUNNING,
                  attempts=1, worker_id=worker, created_at=now, started_at=now, heartbeat_at=now, stage="started",
                  message=f"run by {worker}")
        with self._sessions() as session, session.begin():
            session.add(job)
        return job

    def get(self, job_id: int) -> Job | None:
        with self._sessions() as session:
            return session.get(Job, job_id)

    # -- the worker's side --------------------------------------------------------------------
    def claim(self, claimer: str) -> Job | None:
        """Atomically take the oldest queued job for ``claimer``; None when the queue is empty.

        A plain read first: an idle executor polling the queue then never takes SQLite's write lock.
        """
        with self._sessions() as session:
            if session.scalar(select(Job.id).where(Job.status == JobStatus.QUEUED).limit(1)) is None:
                return None
        oldest = select(Job.id).where(Job.status == JobStatus.QUEUED).order_by(Job.created_at, Job.id).limit(1)
        if self.engine.dialect.name == "postgresql":
            oldest = oldest.with_for_update(skip_locked=True)
        now = utcnow()
        statement = (
            update(Job)
            .where(Job.id == oldest.scalar_subquery(), Job.status == JobStatus.QUEUED)
            .values(status=JobStatus.RUNNING, worker_id=claimer, attempts=Job.attempts + 1, started_at=now,
                    heartbeat_at=now, finished_at=None, stage="claimed", progress=0.0, error=None,
                    message=f"claimed by {claimer}")
            .returning(Job.id)
        )
        with self._sessions() as session, session.begin():
            job_id = session.execute(statement).scalar_one_or_none()
        return None if job_id is None else self.get(job_id)

    def reassign(self, job_id: int, old: str, new: str) -> bool:
        """Hand a claimed job from its claimer to the worker process it started."""
        return self._fenced(job_id, old, worker_id=new, heartbeat_at=utcnow())

    def heartbeat(self, job_id: int, worker: str) -> bool | None:
        """Record that ``worker`` is alive; returns the cancel flag, or None if the job is no longer ours."""
        with self._sessions() as session, session.begin():
            row = session.execute(
                update(Job).where(Job.id == job_id, Job.worker_id == worker, Job.status == JobStatus.RUNNING)
                .values(heartbeat_at=utcnow()).returning(Job.cancel_requested)
            ).one_or_none()
        return None if row is None else bool(row[0])

    def report(self, job_id: int, worker: str, progress: float, stage: str, message: str, log_tail: str) -> bool | None:
        """Write progress (and a heartbeat); returns the cancel flag, None if the job is no longer ours."""
        with self._sessions() as session, session.begin():
            row = session.execute(
                update(Job).where(Job.id == job_id, Job.worker_id == worker, Job.status == JobStatus.RUNNING)
                .values(progress=min(1.0, max(0.0, float(progress))), stage=stage[:200], message=message,
                        log_tail=log_tail[-LOG_TAIL_CHARS:], heartbeat_at=utcnow())
                .returning(Job.cancel_requested)
            ).one_or_none()
        return None if row is None else bool(row[0])

    def finish(self, job_id: int, worker: str, status: JobStatus, *, result: dict[str, Any] | None = None,
               error: str | None = None, message: str | None = None, log_tail: str | None = None) -> bool:
        """End a running job owned by ``worker``; False if it was taken from it meanwhile."""
        values: dict[str, Any] = {"status": status, "finished_at": utcnow(), "result": result, "error": error}
        if status == JobStatus.SUCCEEDED:
            values.update(progress=1.0, stage="done")
        if message is not None:
            values["message"] = message
        if log_tail is not None:
            values["log_tail"] = log_tail[-LOG_TAIL_CHARS:]
        return self._fenced(job_id, worker, **values)

    def _fenced(self, job_id: int, worker: str, **values: Any) -> bool:
        with self._sessions() as session, session.begin():
            done = session.execute(
                update(Job).where(Job.id == job_id, Job.worker_id == worker, Job.status == JobStatus.RUNNING)
                .values(**values).returning(Job.id)
            ).scalar_one_or_none()
        return done is not None

    # -- the API's side ------------------------------------------------------------------------
    def cancel(self, job_id: int) -> Job | None:
        """Request cancellation: a queued job is cancelled at once, a running one is told to stop."""
        now = utcnow()
        with self._sessions() as session, session.begin():
            session.execute(
                update(Job).where(Job.id == job_id, Job.status == JobStatus.QUEUED)
                .values(status=JobStatus.CANCELLED, cancel_requested=True, finished_at=now,
                        message="cancelled before it started")
            )
            session.execute(
                update(Job).where(Job.id == job_id, Job.status == JobStatus.RUNNING)
                .values(cancel_requested=True, message="cancel requested")
            )
        return self.get(job_id)

    # -- recovery ------------------------------------------------------------------------------
    def recover(self, stale_s: float, dead_workers: Sequence[str] = (), ours: Collection[int] | None = None,
                now: datetime | None = None) -> list[Recovered]:
        """Take back running jobs whose worker is dead or, on another host, whose heartbeat is older
        than ``stale_s``.

        ``dead_workers`` are worker ids known dead (their process is gone); a job of an executor on
        this host whose process is gone is found here too, so a restarted server does not wait for
        the heartbeat to age. On this host the processes are the truth: a job whose executor and
        worker processes are alive is left to that executor (it sees its worker exit and enforces the
        job's timeout), however late its heartbeat, so a busy machine never requeues a live job. The
        heartbeat's age decides only for jobs of other hosts, whose processes cannot be seen. Each job
        is requeued while attempts remain, else failed; a job with a cancel request is cancelled.
        ``ours`` (given by an executor) are the jobs the calling process runs: any other job that
        names this process as its executor is left over from an earlier process that had the same pid.
        """
        now = now or utcnow()
        cutoff = now - timedelta(seconds=stale_s)
        host = socket.gethostname()
        recovered: list[Recovered] = []
        with self._sessions() as session:
            running = list(session.scalars(select(Job).where(Job.status == JobStatus.RUNNING)))
        for job in running:
            job_host, executor_pid, child_pid = pids_of(job.worker_id)
            reason = None
            if job.worker_id in dead_workers:
                reason = "its worker process died"
            elif job_host == host and executor_pid is not None and not pid_alive(executor_pid):
                reason = "its executor process died"
            elif job_host == host and executor_pid == os.getpid() and ours is not None and job.id not in ours:
                reason = "its executor restarted"
            elif job_host == host and child_pid is not None and executor_pid != os.getpid() \
                    and not pid_alive(child_pid):
                reason = "its worker process died"
            elif job_host == host and executor_pid is not None:
                continue  # alive on this host: its executor supervises it
            elif job.heartbeat_at is None or job.heartbeat_at < cutoff:
                reason = f"no heartbeat for {stale_s:g} s"
            if reason is None:
                continue
            outcome = self._take_back(job, reason, now)
            if outcome is not None:
                recovered.append(outcome)
        return recovered

    def take_back(self, job_id: int, worker: str, reason: str, count_attempt: bool = True) -> Recovered | None:
        """Recover one running job held by ``worker`` (e.g. its process was seen exiting).

        ``count_attempt=False`` (a graceful shutdown stopped it) requeues it without spending an attempt.
        """
        job = self.get(job_id)
        if job is None or job.status != JobStatus.RUNNING or job.worker_id != worker:
            return None
        return self._take_back(job, reason, utcnow(), count_attempt)

    def _take_back(self, job: Job, reason: str, now: datetime, count_attempt: bool = True) -> Recovered | None:
        """Requeue (attempts left), fail (none left) or cancel (requested) a running job, if still as seen."""
        values: dict[str, Any] = {}
        if job.cancel_requested:
            status, verb = JobStatus.CANCELLED, "cancelled"
        elif not count_attempt:
            status, verb = JobStatus.QUEUED, "requeued"
            values["attempts"] = max(0, job.attempts - 1)
        elif job.attempts < job.max_attempts:
            status, verb = JobStatus.QUEUED, f"requeued (attempt {job.attempts} of {job.max_attempts} lost)"
        else:
            status, verb = JobStatus.FAILED, f"failed after {job.attempts} attempt(s)"
        message = f"{verb}: {reason}"
        values.update(status=status, message=message, worker_id=None)
        if status == JobStatus.QUEUED:
            values.update(stage="queued", progress=0.0, started_at=None, heartbeat_at=None)
        else:
            values.update(finished_at=now, error=message)
        with self._sessions() as session, session.begin():
            done = session.execute(
                update(Job).where(and_(Job.id == job.id, Job.status == JobStatus.RUNNING,
                                       Job.worker_id == job.worker_id))
                .values(**values).returning(Job.id)
            ).scalar_one_or_none()
        return None if done is None else Recovered(job.id, status, message)
