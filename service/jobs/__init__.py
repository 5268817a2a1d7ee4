"""Training and evaluation jobs: the jobs table as the queue, a local process executor, workers.

* :mod:`service.jobs.queue` — claim, heartbeat, progress, finish, cancel and recover, each one
  conditional UPDATE on the ``jobs`` table (the queue and the truth);
* :mod:`service.jobs.executor` — :class:`LocalExecutor`, which supervises spawned worker processes
  (the server runs one in-process, ``vprloc worker`` runs one on its own);
* :mod:`service.jobs.worker` — the worker process: heartbeats, throttled progress, cancellation;
* :mod:`service.jobs.tasks` — what a training and an evaluation do;
* :mod:`service.jobs.catalog` — the ``maps``/``map_versions`` rows kept in step with the store.

A Ray executor is not implemented (what it would take: the docstring of :mod:`service.jobs.executor`).
"""
from .config import ExecutorSettings
from .executor import LocalExecutor
from .queue import JobQueue

__all__ = ["ExecutorSettings", "JobQueue", "LocalExecutor"]
