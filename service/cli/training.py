"""A training run in this process, recorded as a job (``vprloc map train`` / ``map extend`` without ``--http``).

The run is :func:`service.ops.jobs.train_here` (the job born running, its heartbeat, throttled log
tail and cancel check, the version's row kept in step); this module shows its progress and says how
it ended. ``vprloc jobs cancel ID`` from another shell stops it between epochs.
"""
from __future__ import annotations

from .failures import CLIError, RuntimeFailure


def train_here(ops, name: str, version: int | None, techniques: tuple[str, ...], seed: int, say,
               params: dict | None = None, done=None) -> int:
    """Train map ``name`` v``version`` (default: the newest) here; ``done(info, job_id)`` is the last line."""
    from ..ops import jobs as job_ops
    from ..ops import versions
    from ..ops.errors import Conflict

    started: dict = {}

    def on_start(job, info) -> None:
        started.update(job=job, info=info)
        say.line(f"training job {job.id}: map '{info.map}' v{info.version}, {', '.join(job.params['techniques'])}")

    try:
        job, trained = job_ops.train_here(ops, name, version, techniques, params or {}, seed,
                                          progress=lambda fraction, stage, message: say(f"{stage}: {message}",
                                                                                         fraction),
                                          started=on_start)
    except Conflict as exc:
        if versions.latest_or(ops, name, version).ready:  # training an immutable version: a wrong request
            raise CLIError(str(exc)) from None
        raise
    finally:
        say.close()
    if trained is None:
        info = started["info"]
        raise RuntimeFailure(f"training job {job.id} cancelled; map '{info.map}' v{info.version} is not trained")
    print(done(trained, job.id) if done is not None else
          f"map {trained.map} version {trained.version}: {trained.status} ({', '.join(techniques)}); job {job.id}")
    return 0
