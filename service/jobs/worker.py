"""A worker process: runs one claimed job, reporting heartbeats and progress to the jobs table.

Started by :class:`service.jobs.executor.LocalExecutor` with the multiprocessing *spawn* context
(a fresh interpreter: no inherited gRPC threads, locks or CUDA state). It

1. takes the job over from its executor (``worker_id`` becomes ``host:executor_pid/own_pid``);
2. asks the kernel to kill it if the executor dies (``PR_SET_PDEATHSIG``), and also checks its
   parent pid in the heartbeat thread, so a server killed with ``kill -9`` leaves no orphan
   training that would keep a version locked and a heartbeat fresh;
3. heart-beats every ``heartbeat_s`` from a thread (a long epoch does not look like death), and
   exits at once when the row is no longer its own (it was presumed dead and recovered);
4. reports progress at most every ``progress_interval_s`` (the log tail keeps a stage's first and
   last line and one per 10 %, see :class:`service.progress.Throttle`), and raises :class:`JobCancelled` from
   the progress callback once a cancel was requested, which stops a training between epochs;
5. writes the outcome: ``succeeded`` with a result, ``cancelled``, or ``failed`` with the error.
   An error of the job itself (bad parameters, unreadable data) is not retried: only a lost
   worker is.

The work itself is done by a :class:`Backend`: :class:`Backend` runs it in this process;
:class:`service.jobs.ray_executor.RayBackend` connects this process to a Ray cluster as a driver and
trains there. Everything above is the same for both.
"""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from ..db.engine import make_engine, session_factory
from ..db.models import Evaluation, JobKind, JobStatus
from ..progress import Throttle
from ..store.models_store import FitFunction, ModelsStore, StoreError
from . import catalog, tasks
from .config import ExecutorSettings
from .queue import JobQueue, worker_id_of

log = logging.getLogger("vprloc.jobs")

#: Exit status of a worker that found its job taken away (presumed dead, recovered elsewhere).
EXIT_JOB_LOST = 3
#: Exit status of a worker whose executor died.
EXIT_ORPHANED = 4
#: Exit status of a worker whose backend could not start (e.g. the Ray cluster is unreachable).
EXIT_BACKEND_UNAVAILABLE = 5
LOG_LINES = 200


#: ``mirror(sessions, store, map, version, training)``: bring a version's database row in step with the
#: store (``training``: a worker starts training it). The executor's owner gives it
#: (:func:`service.ops.jobs.make_executor`); without one nothing is mirrored.
VersionMirror = Callable[[sessionmaker[Session], ModelsStore, str, int, bool], None]


class JobCancelled(Exception):
    """Raised from the progress callback once the job's cancellation was requested."""


class _JobLost(BaseException):
    """The job row no longer names this worker: stop without writing anything."""


class BackendUnavailable(Exception):
    """The backend cannot do any work now (e.g. no Ray cluster answers): the job is given back to
    the executor (requeued while attempts remain), not failed as a job error."""


class Backend:
    """Does a job's work in this process (the local executor). Subclasses may do it elsewhere.

    Made once per job in the worker process from the executor settings; :meth:`close` at the end.
    """

    name = "local"

    def __init__(self, settings: ExecutorSettings) -> None:
        self.settings = settings

    #: how a fitting task fits each technique (None: in this process); see ModelsStore.train_version
    fit: FitFunction | None = None

    def describe(self) -> str:
        return "in this process"

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class JobKindSpec:
    """How a worker runs one kind of job (the single place a new kind is added, with its enum value)."""

    #: the work, a function of :mod:`service.jobs.tasks`: ``task(store, params, progress[, fit=])``
    task: Callable[..., dict[str, Any]]
    #: it trains a map version: the version's row is mirrored while it runs and after, the executor
    #: recovers the store after a crash, and the server swaps the version in once it succeeds
    writes_version: bool = False
    #: it fits techniques, so it takes the backend's ``fit`` (Ray trains an ensemble's nets there)
    fits: bool = False
    #: turns the task's output into the job's stored result (may write rows): ``record(sessions,
    #: job_id, params, output)``; without one the output is the result
    record: Callable[..., dict[str, Any]] | None = None


def _record_evaluation(sessions, job_id: int, params: dict[str, Any], doc: dict[str, Any]) -> dict[str, Any]:
    """Store an evaluation's document as an ``evaluations`` row; the job keeps a summary."""
    version_id = catalog.version_row_id(sessions, params["map"], int(params["version"]))
    evaluation_id = None
    if version_id is not None:
        with sessions() as session, session.begin():
            row = Evaluation(job_id=job_id, map_version_id=version_id, methods=list(params["methods"]),
                             results=doc)
            session.add(row)
            session.flush()
            evaluation_id = row.id
    summary = {name: {k: v for k, v in res.items() if k != "per_query"} for name, res in doc["methods"].items()}
    return {"evaluation_id": evaluation_id, "plots": doc["plots"], "metrics": summary}


#: Every kind of job, and how it runs.
KINDS: dict[JobKind, JobKindSpec] = {
    JobKind.TRAIN: JobKindSpec(tasks.train, writes_version=True, fits=True),
    JobKind.EVALUATE: JobKindSpec(tasks.evaluate, record=_record_evaluation),
}


def kind_spec(kind: JobKind | str) -> JobKindSpec:
    """The spec of a kind of job; ValueError for a kind this build does not know."""
    try:
        return KINDS[JobKind(kind)]
    except (KeyError, ValueError):
        raise ValueError(f"unknown job kind {getattr(kind, 'value', kind)!r} (known: "
                         f"{', '.join(k.value for k in KINDS)})") from None


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the thread that started it ends (best effort elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Reporter:
    """The progress callback of one job: throttled DB writes, a log tail, the cancel check (raises
    :class:`JobCancelled` once a cancel was requested)."""

    def __init__(self, queue: JobQueue, job_id: int, worker: str, interval_s: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.queue, self.job_id, self.worker, self.interval_s = queue, job_id, worker, interval_s
        self.lines: deque[str] = deque(maxlen=LOG_LINES)
        self.throttle = Throttle(clock=clock)  # the log's lines: a stage's first, last, per 10 %
        self.cancelled = threading.Event()
        self.t0 = time.monotonic()
        self._last_write = 0.0
        self._last_stage = ""
        self._last_message = ""
        self._lock = threading.Lock()

    def log(self, message: str) -> None:
        with self._lock:
            self.lines.append(f"[{time.monotonic() - self.t0:7.1f}s] {message}")

    @property
    def tail(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def __call__(self, fraction: float, stage: str, message: str) -> None:
        if message != self._last_message and self.throttle(f"{stage}: {message}", fraction):
            self.log(f"{stage}: {message}")
        self._last_message = message
        now = time.monotonic()
        if stage != self._last_stage or now - self._last_write >= self.interval_s:
            self._last_stage, self._last_write = stage, now
            flag = self.queue.report(self.job_id, self.worker, fraction, stage, message, self.tail)
            if flag is None:
                raise _JobLost()
            if flag:
                self.cancelled.set()
        if self.cancelled.is_set():
            raise JobCancelled("cancel requested")


def beat_here(queue: JobQueue, job_id: int, worker: str, every_s: float, reporter: Reporter,
              stop: threading.Event) -> None:
    """Heartbeat of a job the calling process runs itself (:meth:`JobQueue.start_here`), from a thread
    until ``stop``: a cancel request sets ``reporter.cancelled`` (its next progress call raises)."""
    while not stop.wait(every_s):
        try:
            if queue.heartbeat(job_id, worker):
                reporter.cancelled.set()
        except Exception:  # a database hiccup: try again next beat; staleness decides in the end
            log.exception("heartbeat of job %s failed", job_id)


def _heartbeat(queue: JobQueue, job_id: int, worker: str, parent_pid: int, every_s: float,
               reporter: Reporter, stop: threading.Event) -> None:
    while not stop.wait(every_s):
        if os.getppid() != parent_pid:
            os._exit(EXIT_ORPHANED)  # the executor died: its restart recovers this job
        try:
            flag = queue.heartbeat(job_id, worker)
        except Exception:  # a database hiccup: try again next beat; staleness decides in the end
            log.exception("heartbeat of job %s failed", job_id)
            continue
        if flag is None:
            os._exit(EXIT_JOB_LOST)
        if flag:
            reporter.cancelled.set()


def run_job(database_url: str, data_dir: str, job_id: int, executor: str, parent_pid: int,
            settings: dict[str, Any], backend_class: type[Backend] = Backend,
            mirror: VersionMirror | None = None) -> None:
    """Process entry point (must be importable for spawn): run job ``job_id`` claimed by ``executor``
    with a ``backend_class(settings)``; ``mirror`` keeps a trained version's row in step with the store."""
    _die_with_parent()
    if os.getppid() != parent_pid:
        os._exit(EXIT_ORPHANED)
    config = ExecutorSettings(**settings)
    engine = make_engine(database_url)
    sessions = session_factory(engine)
    queue = JobQueue(sessions)
    worker = worker_id_of(executor, os.getpid())
    if not queue.reassign(job_id, executor, worker):
        os._exit(EXIT_JOB_LOST)
    job = queue.get(job_id)
    assert job is not None
    store = ModelsStore(Path(data_dir))
    reporter = Reporter(queue, job_id, worker, config.progress_interval_s)
    reporter.log(f"attempt {job.attempts} of {job.max_attempts} in worker {worker}")
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, daemon=True,
                            args=(queue, job_id, worker, parent_pid, config.heartbeat_s, reporter, stop))
    beat.start()
    backend: Backend | None = None
    try:
        try:
            backend = backend_class(config)
        except BackendUnavailable as exc:  # not the job's fault: the executor requeues it (or fails it)
            reporter.log(f"backend {backend_class.name} unavailable: {exc}")
            queue.report(job_id, worker, 0.0, "claimed", f"backend unavailable: {exc}", reporter.tail)
            os._exit(EXIT_BACKEND_UNAVAILABLE)
        reporter.log(f"running {backend.describe()}")
        status, result, error = JobStatus.SUCCEEDED, None, None
        try:
            result = _dispatch(job.kind, dict(job.params), store, sessions, job_id, reporter, backend, mirror)
        except JobCancelled:
            status, error = JobStatus.CANCELLED, "cancelled on request"
        except _JobLost:
            os._exit(EXIT_JOB_LOST)
        except Exception as exc:  # the job's own failure: recorded, not retried
            status, error = JobStatus.FAILED, _describe(exc)
            reporter.log(traceback.format_exc(limit=8))
        if job.kind in KINDS and KINDS[job.kind].writes_version and mirror is not None:
            mirror(sessions, store, job.params["map"], int(job.params["version"]), False)
        reporter.log(f"{status.value}" + (f": {error}" if error else ""))
        queue.finish(job_id, worker, status, result=result, error=error,
                     message=error or "done", log_tail=reporter.tail)
    finally:
        stop.set()
        if backend is not None:
            backend.close()
        engine.dispose()


def _dispatch(kind: JobKind, params: dict[str, Any], store: ModelsStore, sessions, job_id: int,
              reporter: Reporter, backend: Backend, mirror: VersionMirror | None = None) -> dict[str, Any]:
    spec = kind_spec(kind)
    if spec.writes_version and mirror is not None:
        mirror(sessions, store, params["map"], int(params["version"]), True)
    extra = {"fit": backend.fit} if spec.fits and backend.fit is not None else {}
    output = spec.task(store, params, reporter, **extra)
    return spec.record(sessions, job_id, params, output) if spec.record is not None else output



def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text if isinstance(exc, (StoreError, ValueError)) else f"{type(exc).__name__}: {text}"
