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
* :mod:`service.jobs.catalog` — the ``maps``/``map_versions`` rows kept in step with the store.
"""
from .config import ExecutorSettings
from .executor import LocalExecutor, make_executor
from .queue import JobQueue

__all__ = ["ExecutorSettings", "JobQueue", "LocalExecutor", "make_executor"]
