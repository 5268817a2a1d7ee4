"""The Ray executor against a real local Ray cluster (``ray start --head`` in a subprocess).

* a training through ``vprloc worker`` selected by ``RAY_ADDRESS`` produces byte-identical model files
  to the same training through ``vprloc worker --executor local`` (RAY_ADDRESS still set);
* a cancel stops the Ray tasks between epochs (no task left running, the version cancelled, not stuck);
* a task whose Ray worker process is killed is rerun by Ray, the job keeping its attempt; then a killed
  driver (the job's worker process) is requeued by the executor, its Ray tasks die with it, and the
  second attempt's model equals a local training's, byte for byte.

The recovery test's kills are gated, not raced: the training task that is not killed is frozen
(SIGSTOP) from the moment both tasks are seen running until the driver is dead, so the job cannot end
before the kills however short its training; the training only has to outlast the test's look at the
running tasks (a few polls), not the kill sequence.
"""
from __future__ import annotations

import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from queue import Empty, Queue

import pytest

pytest.importorskip("ray", reason="ray is not installed: pip install -e '.[ray]' (the test extra includes it)")

from service.db.engine import make_engine, migrate, session_factory  # noqa: E402
from service.db.models import JobKind, JobStatus  # noqa: E402
from service.jobs import ExecutorSettings, catalog  # noqa: E402
from service.jobs.queue import JobQueue, pid_alive  # noqa: E402
from service.jobs.ray_executor import RayExecutor  # noqa: E402
from service.store import ModelsStore  # noqa: E402
from service.vpr.datasets import synthetic_route  # noqa: E402
from tests.support.server import encode_all  # noqa: E402
from tests.support import REPO
from tests.support.waits import patience_s, wait_for  # noqa: E402

pytestmark = [pytest.mark.timeout(3600), pytest.mark.slow]  # a safety net only: the waits are for events

PLACES = 40
#: Trainings of the 82 nets on 40 places (full batch, ~2 ms per epoch on one core). The slow ones use a
#: tiny learning rate: once the nets fit (loss ~1e-3) an epoch costs ~40x more, whatever the executor.
QUICK = {"region_drosonet": {"epochs": 10, "lr": 1e-2}}
#: The recovery test's: each task trains for seconds (its 41 nets on one core), ample for the test to see it
#: run; one of them is then frozen until the kills are done (see the module docstring).
RECOVERY = {"region_drosonet": {"epochs": 400, "lr": 1e-6}}
ENDLESS = {"region_drosonet": {"epochs": 1_000_000, "lr": 1e-6}}
#: Executor settings of the tests: quick polls, heartbeats and progress writes.
FAST_ENV = {"VPRLOC_JOBS_POLL_S": "0.2", "VPRLOC_JOBS_HEARTBEAT_S": "0.5", "VPRLOC_JOBS_STALE_S": "6",
            "VPRLOC_JOBS_CANCEL_GRACE_S": "6", "VPRLOC_JOBS_PROGRESS_INTERVAL_S": "0.2"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """A one-node Ray cluster of 2 CPUs, lean (no dashboard, 200 MB object store); yields its address.

    Token authentication on, with a token made for the test (``RAY_AUTH_TOKEN``, inherited by the
    drivers the test starts).
    """
    ray_cli = Path(sys.executable).with_name("ray")
    temp_dir = tempfile.mkdtemp(prefix="vprloc-ray-")  # short: Ray's socket paths must fit 107 bytes
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN", "RAY_ADDRESS")}
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(16)
    os.environ.pop("RAY_ADDRESS", None)
    head = subprocess.Popen(
        [str(ray_cli), "start", "--head", "--block", "--port", str(_free_port()), "--num-cpus", "2",
         "--include-dashboard", "false", "--object-store-memory", str(200 * 1024**2), "--disable-usage-stats",
         "--temp-dir", temp_dir, "--ray-client-server-port", str(_free_port()),
         "--dashboard-agent-listen-port", str(_free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    lines: Queue[str | None] = Queue()

    def read() -> None:  # all of its output, so the pipe never fills
        for line in head.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    address, seen = None, []
    deadline = time.monotonic() + patience_s()  # an outer bound: the event is its address line
    while address is None and time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1)
        except Empty:
            continue
        if line is None:
            break
        seen.append(line)
        match = re.search(r"ray start --address='([^']+)'", line)  # printed once the runtime started
        address = match.group(1) if match else None
    if address is None:
        os.killpg(head.pid, signal.SIGKILL)
        raise AssertionError("ray start --head did not start:\n" + "".join(seen[-30:]))
    try:
        yield address
    finally:
        head.send_signal(signal.SIGTERM)  # --block: stops every process of the cluster
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(head.pid, signal.SIGKILL)  # whatever of its process group is left
        except ProcessLookupError:
            pass
        head.wait(10)
        shutil.rmtree(temp_dir, ignore_errors=True)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture
def jobs_db(tmp_path, sqlite_url):
    """(data dir, database URL, queue) with one map ``route`` of PLACES synthetic places, 3 equal versions."""
    migrate(sqlite_url)
    data = tmp_path / "data"
    store = ModelsStore(data)
    files = [(f"ref{i:04d}.png", b) for i, b in enumerate(encode_all(synthetic_route(PLACES, seed=0)[0]))]
    engine = make_engine(sqlite_url)
    sessions = session_factory(engine)
    for _ in range(3):
        catalog.sync_version(sessions, store.create_version("route", files))
    yield data, sqlite_url, JobQueue(sessions)
    engine.dispose()


def submit_train(queue: JobQueue, version: int, params: dict, max_attempts: int = 3) -> int:
    job = queue.submit(JobKind.TRAIN, {"map": "route", "version": version, "techniques": list(params) + ["hog"],
                                       "params": params, "seed": 7}, max_attempts=max_attempts)
    return job.id


def _job_progress(queue: JobQueue, job_id: int):
    job = queue.get(job_id)
    return job.status, job.attempts, job.stage, job.message, job.progress


def wait_status(queue: JobQueue, job_id: int, statuses=("succeeded", "failed", "cancelled")):
    """The event: the job reaches one of ``statuses``. It may be slow on a busy machine: the wait fails
    only when the job's row shows no progress (status, stage, message, progress) for the patience."""
    def reached():
        job = queue.get(job_id)
        return job if job.status.value in statuses else None

    return wait_for(reached, f"job {job_id} never reached {'/'.join(statuses)}",
                    progress=lambda: _job_progress(queue, job_id))


def wait_epochs(queue: JobQueue, job_id: int):
    """Wait until the job's Ray tasks report epochs (they run); returns the job row."""
    def training():
        job = queue.get(job_id)
        assert job.status in (JobStatus.QUEUED, JobStatus.RUNNING), (job.status, job.error)
        return job if job.stage == "fit:region_drosonet" and "epoch" in (job.message or "") else None

    return wait_for(training, f"job {job_id} never trained an epoch on Ray",
                    progress=lambda: _job_progress(queue, job_id))


def start_training_on_ray(queue: JobQueue, params: dict) -> int:
    """Submit a training of version 1 and wait until both of its Ray tasks run; returns the job id."""
    job_id = submit_train(queue, 1, params)
    wait_epochs(queue, job_id)
    wait_until(lambda: len(slice_task_pids()) == 2, "the two training tasks are not running",
               alive=lambda: queue.get(job_id).status == JobStatus.RUNNING)
    return job_id


def slice_task_pids() -> set[int]:
    """Processes of this host running a Ray training task (their title is ``ray::train_slice``)."""
    pids = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if cmdline.startswith(b"ray::train_slice"):
                pids.add(int(entry.name))
    return pids


def wait_until(predicate, what: str, alive=None) -> None:
    """The event ``predicate()``; the patience (VPRLOC_TEST_PATIENCE_S) is only an outer bound; fails at
    once when ``alive()`` turns false (what it waits on is gone)."""
    wait_for(predicate, what, alive=alive)


def model_files(data: Path, version: int) -> dict[str, str]:
    """technique -> sha256 of its safetensors file, from the version's manifest (verified)."""
    store = ModelsStore(data)
    info = store.version_info("route", version)
    assert info.status == "ready", info
    assert store.verify("route", version) == []
    return {name: record.sha256 for name, record in info.techniques.items()}


def ray_executor(data: Path, url: str, address: str) -> RayExecutor:
    """An in-process Ray executor with quick polls; one torch thread per task (two tasks on two cores:
    more threads would oversubscribe them; on 40 places the model does not depend on it)."""
    settings = ExecutorSettings(poll_s=0.2, heartbeat_s=0.5, stale_s=6, cancel_grace_s=6, progress_interval_s=0.2,
                                executor="ray", ray_address=address, ray_task_threads=1)
    return RayExecutor(url, data, settings)


class Worker:
    """``vprloc worker`` as a child process; the first line says which executor it runs."""

    def __init__(self, data: Path, url: str, env: dict[str, str], *flags: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--data-dir", str(data), "--database-url", url, *flags],
            cwd=REPO, env={**os.environ, **FAST_ENV, **env}, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True)
        self.banner = self.process.stdout.readline()
        assert self.banner, f"vprloc worker exited ({self.process.wait()})"

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(30)


def test_ray_training_matches_local_executor(ray_cluster, jobs_db):
    data, url, queue = jobs_db
    timings = {}
    for version, env, flags, where in ((1, {"RAY_ADDRESS": ray_cluster}, (), "as a Ray driver"),
                                       (2, {"RAY_ADDRESS": ray_cluster}, ("--executor", "local"), "in this process")):
        worker = Worker(data, url, env, *flags)
        try:
            assert ("Ray cluster" in worker.banner) == (version == 1), worker.banner
            t0 = time.monotonic()
            job = wait_status(queue, submit_train(queue, version, QUICK))
            timings[where] = time.monotonic() - t0
        finally:
            worker.stop()
        assert job.status == JobStatus.SUCCEEDED, (job.error, job.log_tail)
        assert where in job.log_tail, job.log_tail
        assert job.attempts == 1
    ray_model, local_model = model_files(data, 1), model_files(data, 2)
    assert set(ray_model) == {"region_drosonet", "hog"}
    assert ray_model == local_model  # byte-identical safetensors files, same seed
    store = ModelsStore(data)
    a, b = store.load_artifact("route", 1, "region_drosonet"), store.load_artifact("route", 2, "region_drosonet")
    assert all((a.arrays()[k] == b.arrays()[k]).all() for k in a.arrays())
    print(f"\ntraining job ({PLACES} places, 82 nets x {QUICK['region_drosonet']['epochs']} epochs + hog), "
          f"wall time from submit: " + ", ".join(f"{k}: {v:.1f} s" for k, v in timings.items()))


def test_ray_cancel_stops_the_tasks_between_epochs(ray_cluster, jobs_db):
    data, url, queue = jobs_db
    executor = ray_executor(data, url, ray_cluster)
    executor.start()
    try:
        job_id = start_training_on_ray(queue, ENDLESS)
        t0 = time.monotonic()
        queue.cancel(job_id)
        job = wait_status(queue, job_id)
        stopped_after = time.monotonic() - t0
    finally:
        executor.stop()
    assert job.status == JobStatus.CANCELLED, (job.status, job.error)
    # the driver stopped between epochs, not the executor's hard stop after its grace period (which says
    # "stopped after the grace period"); no wall-clock bound, which a busy machine may not meet
    assert job.error == "cancelled on request", job.error
    print(f"\ncancel -> cancelled in {stopped_after:.1f} s")
    wait_until(lambda: not slice_task_pids(), "a Ray training task is still running after the cancel")
    info = ModelsStore(data).version_info("route", 1)
    assert info.status == "cancelled", info  # the version says so (not 'failed', not stuck in training)
    assert not (info.path / "artifacts").exists()


def test_ray_recovery_dead_task_is_rerun_dead_driver_is_requeued(ray_cluster, jobs_db):
    """One training: a task's Ray worker is killed (Ray reruns the task, the job keeps its attempt),
    then the driver is killed (the executor requeues the job, Ray stops the driver's tasks); the
    second attempt's model equals a local training's.

    The other task is frozen (SIGSTOP) from before the first kill until the driver is dead: the driver
    needs its result, so the first attempt cannot end before the kills (the gate), whatever the machine's
    speed; it runs again (SIGCONT) before the check that Ray stopped the dead driver's tasks."""
    data, url, queue = jobs_db
    params = RECOVERY
    executor = ray_executor(data, url, ray_cluster)
    executor.start()
    frozen = None
    try:
        job_id = start_training_on_ray(queue, params)
        first = slice_task_pids()
        frozen, victim = sorted(first)
        os.kill(frozen, signal.SIGSTOP)
        os.kill(victim, signal.SIGKILL)
        running = lambda: queue.get(job_id).status == JobStatus.RUNNING  # noqa: E731
        wait_until(lambda: slice_task_pids() - first, "Ray did not rerun the killed task", alive=running)
        job = queue.get(job_id)
        assert job.status == JobStatus.RUNNING and job.attempts == 1, (job.status, job.attempts)
        assert frozen in slice_task_pids()  # still its task: the first attempt cannot have ended

        tasks_before = slice_task_pids()
        driver = executor.running_jobs[job_id]
        os.kill(driver, signal.SIGKILL)
        wait_until(lambda: not pid_alive(driver), "the driver did not die")
        os.kill(frozen, signal.SIGCONT)  # a running task again: Ray must stop it, and the rerun one
        wait_until(lambda: not any(pid_alive(p) for p in tasks_before), "the dead driver's Ray tasks still run")
        frozen = None
        job = wait_status(queue, job_id)  # the second attempt trains the whole schedule again
    finally:
        if frozen is not None and pid_alive(frozen):
            os.kill(frozen, signal.SIGCONT)
        executor.stop()
    assert job.status == JobStatus.SUCCEEDED, (job.error, job.log_tail)
    assert job.attempts == 2, job.attempts
    ModelsStore(data).train_version("route", 2, techniques=["region_drosonet", "hog"], params=params, seed=7)
    assert model_files(data, 1) == model_files(data, 2)
