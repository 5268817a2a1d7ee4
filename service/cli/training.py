"""A training run in this process, recorded as a job (``vprloc map train`` / ``map extend`` without ``--http``).

The job row is born running and heart-beats from a thread; the throttled log tail is kept, and
``vprloc jobs cancel ID`` from another shell stops the training between epochs, so ``vprloc jobs
list`` shows it like a server's job.
"""
from __future__ import annotations

from .failures import CLIError, RuntimeFailure


def train_here(local, name: str, version: int | None, techniques: tuple[str, ...], seed: int, say,
               params: dict | None = None, done=None) -> int:
    """Train map ``name`` v``version`` (default: the newest) here; ``done(info, job_id)`` is the last line."""
    import threading

    from ..db.models import JobKind, JobStatus
    from ..jobs import ExecutorSettings, catalog, manage
    from ..jobs.queue import JobQueue, executor_id
    from ..jobs.worker import JobCancelled, _Reporter
    from ..vpr.techniques import check_trainable

    check_trainable(list(techniques), params or {})  # ValueError: one line, exit 2, before anything is looked up
    store, db = local.store, local.db
    info = store.versions(name)[-1] if version is None else store.version_info(name, version)
    if info.ready:
        raise CLIError(f"map '{info.map}' v{info.version} is already trained (a ready version is immutable); "
                       "create a new version to train again")
    busy = [j for j in manage.active_jobs_on(db, info.map, info.version) if j.kind == JobKind.TRAIN]
    if busy:
        raise RuntimeFailure(f"map '{info.map}' v{info.version} already has training job {busy[0].id}")
    version_id = catalog.sync_version(db, info).id
    queue, worker = JobQueue(db), executor_id()
    record = {"map": info.map, "version": info.version, "techniques": list(techniques), "params": params or {},
              "seed": seed}
    job = queue.start_here(JobKind.TRAIN, record, worker, map_version_id=version_id)
    config = ExecutorSettings()
    reporter = _Reporter(queue, job.id, worker, config.progress_interval_s)
    reporter.log(f"training map '{info.map}' v{info.version} here ({worker}): {', '.join(techniques)}")
    say.line(f"training job {job.id}: map '{info.map}' v{info.version}, {', '.join(techniques)}")
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(config.heartbeat_s):
            if queue.heartbeat(job.id, worker):
                reporter.cancelled.set()

    threading.Thread(target=beat, daemon=True).start()

    def progress(fraction: float, stage: str, message: str) -> None:
        say(f"{stage}: {message}", fraction)
        reporter(fraction, stage, message)

    status, error = JobStatus.SUCCEEDED, None
    try:
        result = store.train_version(info.map, info.version, techniques=techniques, params=params or {}, seed=seed,
                                     progress=progress)
    except JobCancelled:
        status, error, result = JobStatus.CANCELLED, "cancelled on request", None
    except BaseException as exc:
        status, error, result = JobStatus.FAILED, str(exc) or type(exc).__name__, None
        stop.set()
        _finish_here(queue, store, db, job.id, worker, reporter, status, error, info, None)
        raise
    finally:
        stop.set()
        say.close()
    summary = None if result is None else {"map": result.map, "version": result.version, "status": result.status}
    _finish_here(queue, store, db, job.id, worker, reporter, status, error, info, summary)
    if status == JobStatus.CANCELLED:
        raise RuntimeFailure(f"training job {job.id} cancelled; map '{info.map}' v{info.version} is not trained")
    print(done(result, job.id) if done is not None else
          f"map {result.map} version {result.version}: {result.status} ({', '.join(techniques)}); job {job.id}")
    return 0


def _finish_here(queue, store, db, job_id, worker, reporter, status, error, info, result) -> None:
    from ..jobs import catalog
    from ..store import StoreError

    reporter.log(status.value + (f": {error}" if error else ""))
    queue.finish(job_id, worker, status, result=result, error=error, message=error or "done", log_tail=reporter.tail)
    try:
        catalog.sync_version(db, store.version_info(info.map, info.version))
    except StoreError:  # the version went away meanwhile: no row to bring in step
        return
