"""The local executor: claims queued jobs and runs each in a worker process (spawn) it supervises.

One supervisor thread loops every ``poll_s``:

* **reap** — a worker process that exited while its row still says ``running`` under its id died
  (``kill -9``, out of memory, a crash in native code): the job is requeued while attempts remain,
  else failed, and the models store's ``recover()`` marks a half-trained version ``failed``;
* **cancel** — a running job with a cancel request stops by itself at its next epoch boundary (the
  training checks between epochs; the job and version then say "cancelled on request"). Only a worker
  that makes no progress for ``cancel_grace_s`` plus twice its longest step so far (an epoch, as seen
  from its progress writes) is terminated (SIGTERM, then SIGKILL) and the job marked ``cancelled``;
* **timeout** — a job running longer than its ``timeout_seconds`` is terminated and ``failed``;
* **recover** — running jobs of *other* executors that stopped heart-beating (a server or a
  ``vprloc worker`` killed elsewhere) are taken back, see :meth:`JobQueue.recover`;
* **claim** — while a slot is free, the oldest queued job is claimed and a process started.

The server runs one in-process (``ServiceContext.start``); ``vprloc worker`` runs the same class as
a process of its own, sharing the database and the models store.

What a worker process does with its job is its :class:`~service.jobs.worker.Backend`: this class
runs the work in the process itself; :class:`~service.jobs.ray_executor.RayExecutor` is this class
with a backend that makes the process a Ray driver and trains ensembles' nets as Ray tasks. Every
duty above is shared: the Ray executor's driver *is* the supervised worker process, so reaping,
cancelling, timing out and recovering it work the same, and Ray stops a dead driver's tasks.
:func:`make_executor` picks one from the settings (``executor``, or ``ray`` when ``RAY_ADDRESS`` is set).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from sqlalchemy.orm import Session, sessionmaker

from ..db.engine import make_engine, session_factory
from ..db.models import Job, JobKind, JobStatus
from ..store.models_store import ModelsStore, StoreError
from .config import ExecutorSettings
from .queue import JobQueue, executor_id, worker_id_of
from .worker import EXIT_BACKEND_UNAVAILABLE, KINDS, Backend, VersionMirror, run_job

log = logging.getLogger("vprloc.jobs")

#: How long a terminated worker gets between SIGTERM and SIGKILL.
TERMINATE_GRACE_S = 2.0
#: Why a worker process exited without finishing its job, by exit status (else the status itself).
_EXIT_REASONS = {EXIT_BACKEND_UNAVAILABLE: "its worker could not start its backend (see the log)"}


@dataclass
class _Running:
    job_id: int
    kind: JobKind
    params: dict
    process: multiprocessing.process.BaseProcess
    started: float = field(default_factory=time.monotonic)
    timeout_s: float | None = None
    cancel_seen: float | None = None
    #: the job's last progress (stage, message, fraction) as seen here, when it changed, and the longest
    #: gap between two changes so far: about one epoch of a training (which checks for a cancel per epoch)
    last_progress: tuple | None = None
    progress_at: float = field(default_factory=time.monotonic)
    longest_gap: float = 0.0

    def saw(self, row, now: float) -> None:
        progress = (row.stage, row.message, row.progress)
        if progress != self.last_progress:
            if self.last_progress is not None:
                self.longest_gap = max(self.longest_gap, now - self.progress_at)
            self.last_progress, self.progress_at = progress, now

    def cancel_overdue(self, now: float, grace_s: float) -> bool:
        """A cancelled job stops at its next epoch boundary: its worker is stopped by force only when it
        made no progress for twice its longest step so far plus the grace (a worker stuck, not slow)."""
        assert self.cancel_seen is not None
        quiet_since = max(self.cancel_seen, self.progress_at)
        return now - quiet_since >= grace_s + 2 * self.longest_gap and now - self.cancel_seen >= grace_s

    @property
    def worker(self) -> str:
        assert self.process.pid is not None
        return worker_id_of(executor_id(), self.process.pid)


class LocalExecutor:
    """Runs queued jobs in up to ``settings.concurrency`` spawned worker processes.

    Args:
        database_url: the shared database (workers open their own engine on it).
        data_dir: the shared models store root.
        settings: executor settings (default: from ``VPRLOC_JOBS_*``).
        on_finished: called in the supervisor thread with each job row that reached an end state
            here, e.g. to refresh the server's map registry after a training.
        mirror: keeps a trained version's database row in step with the store, in the supervisor and
            in each worker process (:data:`~service.jobs.worker.VersionMirror`; a module-level
            function, handed to spawned processes); without one nothing is mirrored.
    """

    #: what the worker processes do the work with (made in each process from the settings)
    backend: ClassVar[type[Backend]] = Backend

    def __init__(self, database_url: str, data_dir: str | os.PathLike[str], settings: ExecutorSettings | None = None,
                 on_finished: Callable[[Job], None] | None = None, mirror: VersionMirror | None = None) -> None:
        self.database_url = database_url
        self.mirror = mirror
        self.data_dir = Path(data_dir).resolve()
        self.settings = settings or ExecutorSettings()
        self.on_finished = on_finished
        self.engine = make_engine(database_url)
        self.sessions: sessionmaker[Session] = session_factory(self.engine)
        self.queue = JobQueue(self.sessions)
        self.store = ModelsStore(self.data_dir)
        self._mp = multiprocessing.get_context("spawn")
        self._running: dict[int, _Running] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_recover = 0.0

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Recover what dead executors left, then supervise in a background thread."""
        self._recover_others()
        self._thread = threading.Thread(target=self._loop, name="vprloc-executor", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop claiming; terminate running workers and requeue their jobs without spending an attempt
        (they start again on the next executor)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        for run in list(self._running.values()):
            self._terminate(run)
            self._clean_store(run)
            self.queue.take_back(run.job_id, run.worker, "the executor stopped", count_attempt=False)
        self._running.clear()
        self.engine.dispose()

    def request_stop(self) -> None:
        """Ask the loop to end after its current tick (safe from a signal handler)."""
        self._stop.set()

    def run_forever(self) -> None:
        """Supervise in this thread until :meth:`stop` is called from another (``vprloc worker``)."""
        self._recover_others()
        self._loop()

    def describe(self) -> str:
        return "in local worker processes"

    @property
    def running_jobs(self) -> dict[int, int | None]:
        """Job id -> worker pid of the jobs this executor runs now."""
        return {job_id: run.process.pid for job_id, run in self._running.items()}

    # -- the loop ------------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # the database may be briefly away; keep supervising
                log.exception("executor tick failed")
            self._stop.wait(self.settings.poll_s)

    def _tick(self) -> None:
        for run in list(self._running.values()):
            self._supervise(run)
        if time.monotonic() - self._last_recover >= min(self.settings.stale_s / 2, 5.0):
            self._recover_others()
        while len(self._running) < self.settings.concurrency and not self._stop.is_set():
            job = self.queue.claim(executor_id())
            if job is None:
                break
            self._spawn(job)

    def _spawn(self, job: Job) -> None:
        process = self._mp.Process(
            target=run_job, name=f"vprloc-job-{job.id}", daemon=True,
            args=(self.database_url, str(self.data_dir), job.id, executor_id(), os.getpid(),
                  self.settings.model_dump(), self.backend, self.mirror),
        )
        process.start()
        timeout = job.timeout_seconds or self.settings.default_timeout_s
        self._running[job.id] = _Running(job.id, job.kind, dict(job.params), process,
                                         timeout_s=float(timeout) if timeout else None)
        log.info("job %s (%s) started in worker pid %s", job.id, job.kind.value, process.pid)

    def _supervise(self, run: _Running) -> None:
        if not run.process.is_alive():
            run.process.join()
            del self._running[run.job_id]
            self._clean_store(run)  # before the job row changes: whoever sees it end sees a clean store
            code = run.process.exitcode
            reason = _EXIT_REASONS.get(code) if code is not None else None
            lost = self.queue.take_back(run.job_id, run.worker, reason or f"its worker process exited ({code})")
            if lost is None:  # the worker may have died before taking the job over
                lost = self.queue.take_back(run.job_id, executor_id(), "its worker process died at start")
            if lost is not None:
                log.warning("job %s: %s", run.job_id, lost.reason)
            self._notify(run)
            return
        row = self.queue.get(run.job_id)
        if row is None or row.status != JobStatus.RUNNING:
            return  # finishing: the process exits next
        now = time.monotonic()
        run.saw(row, now)
        if row.cancel_requested:
            run.cancel_seen = run.cancel_seen or now
            if run.cancel_overdue(now, self.settings.cancel_grace_s):
                self._terminate(run)
                self._end(run, JobStatus.CANCELLED, "cancelled: the worker was stopped after the grace period")
        elif run.timeout_s is not None and now - run.started >= run.timeout_s:
            self._terminate(run)
            self._end(run, JobStatus.FAILED, f"timed out after {run.timeout_s:g} s")

    def _end(self, run: _Running, status: JobStatus, message: str) -> None:
        """Record the end of a job whose worker was stopped here (cancel after grace, timeout); a
        cancelled training's version says ``cancelled``, not ``failed``."""
        self._running.pop(run.job_id, None)
        self._clean_store(run, cancelled=message if status == JobStatus.CANCELLED else None)
        if not self.queue.finish(run.job_id, run.worker, status, error=message, message=message):
            self.queue.finish(run.job_id, executor_id(), status, error=message, message=message)
        self._notify(run)

    def _terminate(self, run: _Running) -> None:
        if run.process.is_alive():
            run.process.terminate()
            run.process.join(TERMINATE_GRACE_S)
        if run.process.is_alive():
            run.process.kill()
            run.process.join(TERMINATE_GRACE_S)

    def _clean_store(self, run: _Running, cancelled: str | None = None) -> None:
        """After a training worker stopped (killed or finished): recover its version, mirror it. With
        ``cancelled`` (the reason) a version left training says ``cancelled``, not ``failed``."""
        if run.kind in KINDS and KINDS[run.kind].writes_version:
            if cancelled is not None:
                try:
                    self.store.cancel_stopped_training(str(run.params["map"]), int(run.params["version"]), cancelled)
                except (KeyError, ValueError, TypeError):
                    pass  # params without a version: recover() below cleans up
            self.store.recover()
            self._mirror(run.params)

    def _notify(self, run: _Running) -> None:
        """Call ``on_finished`` if the job reached an end state."""
        row = self.queue.get(run.job_id)
        if row is not None and row.status in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED) \
                and self.on_finished is not None:
            try:
                self.on_finished(row)
            except Exception:
                log.exception("on_finished hook failed for job %s", run.job_id)

    def _mirror(self, params: dict) -> None:
        if self.mirror is None:
            return
        try:
            self.mirror(self.sessions, self.store, params["map"], int(params["version"]), False)
        except (StoreError, KeyError, ValueError):
            pass

    def _recover_others(self) -> None:
        self._last_recover = time.monotonic()
        recovered = self.queue.recover(self.settings.stale_s, ours=set(self._running))
        if not recovered:
            return
        self.store.recover()
        for item in recovered:
            log.warning("job %s: %s", item.job_id, item.reason)
            job = self.queue.get(item.job_id)
            if job is not None and job.kind in KINDS and KINDS[job.kind].writes_version:
                self._mirror(dict(job.params))


def queue_depth(sessions: sessionmaker[Session]) -> int:
    """Jobs waiting to be claimed (for metrics and the readiness report)."""
    from sqlalchemy import func, select

    with sessions() as session:
        return int(session.scalar(select(func.count()).select_from(Job).where(Job.status == JobStatus.QUEUED)) or 0)

