"""Training and evaluation jobs: the jobs table as the queue, local and Ray executors, workers.

* :mod:`service.jobs.queue` — claim, heartbeat, progress, finish, cancel and recover, each one
  conditional UPDATE on the ``jobs`` table (the queue and the truth);
* :mod:`service.jobs.executor` — :class:`LocalExecutor`, which supervises spawned worker processes
  (the server runs one in-process, ``vprloc worker`` runs one on its own);
* :mod:`service.jobs.ray_executor` — :class:`RayExecutor`: the same supervision, with each worker
  process a Ray driver that trains an ensemble's nets as Ray tasks (``RAY_ADDRESS`` / ``--executor ray``);
* :mod:`service.jobs.net_training` — the seam: a technique's ensemble trained by a net trainer;
* :mod:`service.jobs.worker` — the worker process: heartbeats, throttled progress, cancellation;
* :mod:`service.jobs.tasks` — what a training and an evaluation do;
* :mod:`service.jobs.catalog` — the ``maps``/``map_versions`` rows kept in step with the store (called
  through :mod:`service.ops.versions`; an executor mirrors through the hook it is given).
"""
from __future__ import annotations

import os
from collections.abc import Callable

from ..db.models import Job
from .config import ExecutorSettings
from .executor import LocalExecutor
from .queue import JobQueue
from .worker import VersionMirror


def make_executor(database_url: str, data_dir: str | os.PathLike[str], settings: ExecutorSettings | None = None,
                  on_finished: Callable[[Job], None] | None = None,
                  mirror: VersionMirror | None = None) -> LocalExecutor:
    """The executor the settings ask for: :class:`LocalExecutor`, or the Ray executor when
    ``settings.resolved_executor`` is ``ray`` (``--executor ray``, ``VPRLOC_JOBS_EXECUTOR=ray`` or
    ``RAY_ADDRESS`` set without ``VPRLOC_JOBS_EXECUTOR=local``); ``mirror``: see :class:`LocalExecutor`
    (:func:`service.ops.jobs.make_executor` gives the database's copy of the store)."""
    settings = settings or ExecutorSettings()
    if settings.resolved_executor == "ray":
        from .ray_executor import RayExecutor

        return RayExecutor(database_url, data_dir, settings, on_finished, mirror)
    return LocalExecutor(database_url, data_dir, settings, on_finished, mirror)


__all__ = ["ExecutorSettings", "JobQueue", "LocalExecutor", "make_executor"]
