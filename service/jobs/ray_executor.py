"""The Ray executor: the local executor's supervision, with each training's nets trained on a Ray cluster.

:class:`RayExecutor` is a :class:`~service.jobs.executor.LocalExecutor` whose worker processes use
:class:`RayBackend`: each job still runs in a spawned process of this host, which claims, heart-beats,
reports progress and writes the outcome exactly as a local job does (:mod:`service.jobs.worker`), and
which is also the job's **Ray driver** (``ray.init(address=...)``). So every duty of the local
executor holds unchanged — a reaped, cancelled, timed-out or orphaned worker process is the driver,
and Ray kills a dead driver's tasks.

What runs on the cluster: a DrosoNet-family technique's training. Its ensemble's nets (RegionDrosoNet:
82) are independent, so they are split into ``ray_slices`` slices (default: the cluster's CPUs), one
task each; the network inputs ``x`` go to the object store once (``ray.put``); each task rebuilds the
ensemble from its ``config()`` and returns ``train_weights(x, schedule, nets=slice)``, which are
exactly those rows of a full training; the driver merges them and the store quantises and saves them
as for a local fit (seam: :mod:`service.jobs.net_training`). Tasks write nothing: the driver writes
the artifacts, atomically, as today. Other techniques (hog, sad, cohog) and evaluations run in the
driver process, as with the local executor (they need the store's files, not a cluster).

* **threads** — each task trains its nets on ``ray_task_threads`` threads, by default this host's CPU
  count (the weights do not depend on it: each net's GEMMs run on one thread); the training GEMMs'
  kernel path (fp32, or bf16 where a CPU has it natively, :mod:`service.vpr.cpu`) is this driver's for
  every task, so a mixed cluster trains the model the local executor would train here, byte for byte
  (fewer threads per task are faster on small nodes; see the ``threads``
  argument of :meth:`~service.vpr.drosonet.DrosoEnsemble.train_weights`);
* **progress** — a small actor (:class:`_Channel`, no CPU) receives every task's per-epoch progress;
  the driver polls it and reports the mean fraction through the job's progress callback;
* **cancellation** — the callback raises once a cancel was requested; the driver then raises the
  channel's flag, which every task checks between epochs (at most every ``_REPORT_S``), waits
  ``_CANCEL_WAIT_S`` for them to stop, and ``ray.cancel(force=True)`` those that did not. After
  ``cancel_grace_s`` the executor terminates the driver process anyway (the local executor's hard stop);
* **a dead task** (its worker process killed, out of memory, a lost node) is rerun by Ray up to
  ``ray_task_retries`` times; it is deterministic, so the model is the same. Beyond that the job fails;
* **a dead driver** is a dead worker process: requeued or failed by the executor that started it,
  or by :meth:`JobQueue.recover` when that executor died too; Ray stops the dead driver's tasks;
* **no cluster** — a driver that cannot connect gives the job back (:class:`BackendUnavailable`):
  requeued while attempts remain, then failed.

Every node needs this package installed (same version) and Ray from the ``ray`` extra.
"""
from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from ..vpr import cpu
from ..vpr.drosonet import DrosoEnsemble, TrainSchedule
from .config import ExecutorSettings
from .executor import LocalExecutor
from .net_training import NetProgress, TrainedNets, fit_with
from .worker import Backend, BackendUnavailable, VersionMirror

log = logging.getLogger("vprloc.jobs")

#: After a cancel, how long the tasks get to stop between epochs before ``ray.cancel(force=True)``.
_CANCEL_WAIT_S = 1.0
#: How often a task reports its epochs to the driver's channel and checks the cancel flag (a round
#: trip to the actor; every epoch would cost more than the epoch itself on small maps).
_REPORT_S = 0.2
#: Ray namespace of the drivers (their actors are anonymous and die with them).
RAY_NAMESPACE = "vprloc"


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


class TrainingCancelled(Exception):
    """Raised inside a Ray task, between epochs, once the driver raised the cancel flag."""


def _remote_parts():
    """The Ray remote function and actor class, defined on first use (Ray is imported lazily)."""
    global _REMOTE
    if _REMOTE is None:
        import ray

        @ray.remote(num_cpus=0)
        class _Channel:
            """Per-epoch progress of one ensemble training's tasks, and its cancel flag."""

            def __init__(self) -> None:
                self.cancelled = False
                self.progress: dict[int, tuple[float, str]] = {}

            def report(self, key: int, fraction: float, message: str) -> bool:
                self.progress[key] = (fraction, message)
                return self.cancelled

            def cancel(self) -> None:
                self.cancelled = True

            def snapshot(self) -> dict[int, tuple[float, str]]:
                return dict(self.progress)

        @ray.remote(num_cpus=1)
        def train_slice(config: dict[str, Any], x: np.ndarray, schedule: dict[str, Any], nets: list[int],
                        threads: int | None, train_path: str, channel,
                        key: int) -> tuple[np.ndarray, np.ndarray | None]:
            """Train nets ``nets`` of the ensemble ``config`` on ``x`` with ``threads`` threads (None: the
            task's CPUs) on the ``train_path`` GEMMs; returns (their float W, the input means)."""
            ensemble = DrosoEnsemble(**config)
            last = [0.0]

            def progress(fraction: float, message: str) -> None:
                """Between epochs: report (and check the cancel flag) at most every _REPORT_S."""
                now = time.monotonic()
                if now - last[0] < _REPORT_S and fraction < 1.0:
                    return
                last[0] = now
                if ray.get(channel.report.remote(key, fraction, message)):
                    raise TrainingCancelled("cancel requested")

            if threads is None:
                threads = int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1)) or 1
            w = ensemble.train_weights(x, TrainSchedule(**schedule), nets=nets, progress=progress, threads=threads,
                                       train_path=train_path)
            return w, (ensemble.mu if ensemble.centering else None)

        _REMOTE = (_Channel, train_slice)
    return _REMOTE


_REMOTE: tuple[Any, Any] | None = None


class RayNetTrainer:
    """A :data:`~service.jobs.net_training.NetTrainer` that trains slices of the nets as Ray tasks.

    Needs a connected driver (``ray.init`` done). ``slices``: tasks per training (None: the
    cluster's CPUs at the time); ``poll_s``: how often progress is relayed (and cancellation seen);
    ``threads``: training threads per task (None: its CPUs, 1); the model does not depend on it, but on
    the ``train`` kernel path, which is the driver's (:meth:`~service.vpr.drosonet.DrosoEnsemble.train_weights`).
    """

    def __init__(self, slices: int | None = None, task_retries: int = 2, poll_s: float = 0.5,
                 threads: int | None = None) -> None:
        self.slices = slices
        self.threads = threads
        self.task_retries = task_retries
        self.poll_s = poll_s

    def plan(self, n_nets: int) -> list[list[int]]:
        """The nets of each task: contiguous, near-equal slices."""
        import ray

        k = self.slices or max(1, int(ray.cluster_resources().get("CPU", 1)))
        return [part.tolist() for part in np.array_split(np.arange(n_nets), min(k, n_nets))]

    def __call__(self, ensemble: DrosoEnsemble, x: np.ndarray, schedule: TrainSchedule,
                 progress: NetProgress | None) -> TrainedNets:
        import ray

        channel_class, train_slice = _remote_parts()
        slices = self.plan(ensemble.n_nets)
        channel = channel_class.remote()
        x_ref = ray.put(np.ascontiguousarray(x))
        task = train_slice.options(max_retries=self.task_retries, retry_exceptions=False)
        train_path = cpu.path("train")  # the driver's, for every task
        pending = {task.remote(ensemble.config(), x_ref, schedule.to_dict(), nets, self.threads, train_path,
                               channel, i): i
                   for i, nets in enumerate(slices)}
        done: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=self.poll_s)
                for ref in ready:
                    done[pending.pop(ref)] = ray.get(ref)  # raises if the task failed for good
                if progress is not None:
                    progress(*self._summary(ray.get(channel.snapshot.remote()), done, len(slices)))
        except BaseException:
            self._stop(channel, list(pending))
            raise
        finally:
            del x_ref
            try:
                ray.kill(channel)
            except Exception:  # the cluster is gone: the actor went with it
                log.warning("could not stop the progress channel of a Ray training")
        weights = np.concatenate([done[i][0] for i in range(len(slices))], axis=0)
        return TrainedNets(weights=weights, mu=done[0][1])

    @staticmethod
    def _summary(snapshot: dict[int, tuple[float, str]], done: dict, n: int) -> tuple[float, str]:
        fractions = [1.0 if i in done else snapshot.get(i, (0.0, ""))[0] for i in range(n)]
        running = [i for i in range(n) if i not in done]
        slowest = min(running, key=lambda i: fractions[i]) if running else None
        tail = f"; slowest: {snapshot.get(slowest, (0.0, 'starting'))[1]}" if slowest is not None else ""
        return sum(fractions) / n, f"Ray: {n} task(s), {len(done)} done{tail}"

    @staticmethod
    def _stop(channel, pending: list) -> None:
        """Cancel: the flag first (tasks stop between epochs), then a hard stop of the rest."""
        import ray

        try:
            ray.get(channel.cancel.remote(), timeout=_CANCEL_WAIT_S)
            if pending:
                _, pending = ray.wait(pending, num_returns=len(pending), timeout=_CANCEL_WAIT_S)
            for ref in pending:
                ray.cancel(ref, force=True)
        except Exception:  # the cluster may be what failed; the driver's exit stops its tasks anyway
            log.exception("stopping the Ray tasks failed")


class RayBackend(Backend):
    """Connects the worker process to the Ray cluster as a driver; trains ensembles' nets there."""

    name = "ray"

    def __init__(self, settings: ExecutorSettings) -> None:
        super().__init__(settings)
        try:
            import ray
        except ImportError as err:
            raise BackendUnavailable("ray is not installed (pip install 'vprloc[ray]')") from err
        self.address = settings.ray_address or "auto"
        try:
            ray.init(address=self.address, namespace=RAY_NAMESPACE, logging_level=logging.WARNING,
                     log_to_driver=False, configure_logging=False)
        except Exception as err:  # ConnectionError, or a RuntimeError when nothing runs at 'auto'
            raise BackendUnavailable(f"cannot connect to the Ray cluster at {self.address}: {err}") from err
        poll = min(0.5, max(0.05, settings.progress_interval_s))
        threads = settings.ray_task_threads or os.cpu_count() or 1  # as the local executor's training here
        self.trainer = RayNetTrainer(settings.ray_slices, settings.ray_task_retries, poll, threads)
        self.fit = fit_with(self.trainer)

    def describe(self) -> str:
        import ray

        cpus = ray.cluster_resources().get("CPU", 0)
        return f"as a Ray driver of {self.address} ({cpus:g} CPUs)"

    def close(self) -> None:
        import ray

        ray.shutdown()


class RayExecutor(LocalExecutor):
    """:class:`LocalExecutor` whose jobs drive a Ray cluster (see the module docstring)."""

    backend: ClassVar[type[Backend]] = RayBackend

    def __init__(self, database_url: str, data_dir: str | os.PathLike[str], settings: ExecutorSettings | None = None,
                 on_finished: Callable | None = None, mirror: VersionMirror | None = None) -> None:
        if not ray_available():
            raise RuntimeError("the Ray executor needs ray: pip install 'vprloc[ray]'")
        super().__init__(database_url, data_dir, settings, on_finished, mirror)

    def describe(self) -> str:
        return f"on the Ray cluster at {self.settings.ray_address or 'auto'}"

