"""Faults of the job system, for real: kill -9 of a worker process, of the whole server, of a
``vprloc worker``, timeouts. After each: no job left running, no half-written artifact, the map
version ready or failed (never stuck in training), and a retried job succeeds.

Backends: the quick scenarios (a kill without attempts left, a timeout, a cancel) run on SQLite and
PostgreSQL; each costly one (servers and workers started, a training done twice) on one of them, the
two shared out: kill -9 of a worker and a separate ``vprloc worker`` beside ``vprloc serve`` on SQLite
(two processes on one database file), kill -9 of the server and a graceful restart on PostgreSQL. The
queue's statements they rely on (claim, the reaper's and the recovery's take-back, a graceful take-back
that spends no attempt, fencing) run on both backends in tests/jobs/test_queue_recovery.py, and
tests/api/test_api.py runs whole trainings and cancels through the executor on both.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from sqlalchemy import select

from service.auth import KeyStore
from service.db.models import Map, MapVersion, MapVersionStatus
from service.db.engine import make_engine, migrate, session_factory
from service.jobs.queue import pid_alive, pids_of
from tests.support.api import TEST_ENV, api_server, client, route, train, upload, wait_job
from tests.support import REPO
from tests.support.waits import wait_for

pytestmark = pytest.mark.timeout(600)

#: Long enough to be killed in the middle (tens of epochs on 20 places), short enough to rerun.
SLOW = {"region_drosonet": {"epochs": 60, "lr": 1e-2, "batch_size": 16}}


def wait_mid_training(http: httpx.Client, job_id: int) -> dict:
    """Wait until the job has trained RegionDrosoNet's first epoch (of many); returns the job. The event;
    the patience (VPRLOC_TEST_PATIENCE_S) counts from the job's last change."""
    last: list[dict] = []

    def training():
        job = http.get(f"/api/v1/jobs/{job_id}", timeout=60).json()
        last[:] = [job]
        if job["status"] == "running" and job["stage"] == "fit:region_drosonet" and "epoch" in (job["message"] or ""):
            assert job["progress"] < 0.9, job
            return job
        assert job["status"] in ("queued", "running"), job
        return None

    return wait_for(training, f"job {job_id} never reached an epoch of RegionDrosoNet",
                    progress=lambda: tuple(last[0].get(k) for k in ("status", "stage", "message")) if last else None)


def worker_pid(job: dict) -> int:
    _, _, child = pids_of(job["worker_id"])
    assert child is not None, job
    return child


def wait_dead(pid: int) -> None:
    wait_for(lambda: not pid_alive(pid), f"process {pid} still alive", interval=0.05)


def assert_clean_version(data_dir: Path, name: str, version: int, status: str | tuple[str, ...]) -> None:
    """The version's manifest says ``status`` (one of) and the folder holds no staging leftovers."""
    from service.store import ModelsStore

    store = ModelsStore(data_dir)
    info = store.version_info(name, version)
    assert info.status in ((status,) if isinstance(status, str) else status), info
    leftovers = [p.name for p in info.path.iterdir() if p.name.startswith("artifacts.tmp")]
    assert leftovers == []
    assert (info.path / "artifacts").exists() == (info.status == "ready")
    if info.status == "ready":
        assert store.verify(name, version) == []
    assert not [p for p in (data_dir / "tmp").iterdir()], "staging leftovers in tmp/"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # one backend: see the docstring
def test_kill_worker_mid_training_is_retried(tmp_path, database_url, monkeypatch):
    refs = route(20)[0]
    with api_server(tmp_path / "data", database_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", refs)
        job = train(http, "route", techniques=("region_drosonet",), params=SLOW)
        running = wait_mid_training(http, job["id"])
        pid = worker_pid(running)
        os.kill(pid, signal.SIGKILL)
        wait_dead(pid)
        done, seen = wait_job(http, job["id"])
        assert done["status"] == "succeeded", done
        assert done["attempts"] == 2
        assert any(s["status"] == "queued" and "requeued" in (s["message"] or "") for s in seen) or \
            "attempt 2 of 3" in done["log_tail"]
        assert worker_pid(done) != pid
        assert http.get("/api/v1/maps/route/versions/1").json()["status"] == "ready"
        assert_clean_version(server.ctx.data_dir, "route", 1, "ready")


def test_kill_worker_without_attempts_left_fails_cleanly(tmp_path, database_url, monkeypatch):
    refs = route(20)[0]
    with api_server(tmp_path / "data", database_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", refs)
        job = train(http, "route", techniques=("region_drosonet",), params=SLOW, max_attempts=1)
        os.kill(worker_pid(wait_mid_training(http, job["id"])), signal.SIGKILL)
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "failed" and "worker process" in done["error"], done
        version = http.get("/api/v1/maps/route/versions/1").json()
        assert version["status"] == "failed" and "died" in version["error"]
        assert_clean_version(server.ctx.data_dir, "route", 1, "failed")


def test_timeout_stops_the_job(tmp_path, database_url, monkeypatch):
    refs = route(20)[0]
    with api_server(tmp_path / "data", database_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", refs)
        job = train(http, "route", techniques=("region_drosonet",),
                    params={"region_drosonet": {"epochs": 100_000, "lr": 1e-2, "batch_size": 16}}, timeout_seconds=8)
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "failed" and "timed out after 8 s" in done["error"], done
        # 'created' when a loaded machine spent the 8 s starting the worker, before training began
        assert_clean_version(server.ctx.data_dir, "route", 1, ("failed", "created"))


def test_cancel_stops_a_training_at_its_next_epoch_even_with_no_grace(tmp_path, database_url, monkeypatch):
    """Cancel means cancel: the training stops by itself at its next epoch boundary (the job says
    "cancelled on request", the version "cancelled"), not killed after a fixed grace period, which a
    slow epoch outlasts (here the grace is 0 s: the old executor killed the worker at once)."""
    from tests.support import api as api_support

    monkeypatch.setitem(api_support.TEST_ENV, "VPRLOC_JOBS_CANCEL_GRACE_S", "0")
    refs = route(20)[0]
    with api_server(tmp_path / "data", database_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", refs)
        job = train(http, "route", techniques=("region_drosonet",),
                    params={"region_drosonet": {"epochs": 1_000_000, "lr": 1e-2, "batch_size": 16}})
        running = wait_mid_training(http, job["id"])
        pid = worker_pid(running)
        assert http.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 202
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "cancelled" and done["error"] == "cancelled on request", done
        wait_dead(pid)
        version = http.get("/api/v1/maps/route/versions/1").json()
        assert version["status"] == "cancelled" and version["error"] == "cancel requested", version
        assert_clean_version(server.ctx.data_dir, "route", 1, "cancelled")
        # the database's copy says so too (the worker's mirror, through service.ops)
        with server.ctx.db() as db:
            row = db.scalars(select(MapVersion).join(Map).where(Map.name == "route")).one()
        assert row.status is MapVersionStatus.CANCELLED and row.error == "cancel requested"


class ServerProcess:
    """``vprloc serve`` (or ``vprloc worker``) as a child process of the test."""

    def __init__(self, verb: str, data_dir: Path, database_url: str, env: dict[str, str]) -> None:
        args = [sys.executable, "-m", "service.cli", verb, "--data-dir", str(data_dir), "--database-url", database_url]
        if verb == "serve":
            args += ["--http-port", "0", "--grpc-port", "0"]
        self.process = subprocess.Popen(args, cwd=REPO, env={**os.environ, **TEST_ENV, **env},
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.process.stdout.readline()
        assert line, f"vprloc {verb} exited ({self.process.wait()})"
        match = re.search(r"HTTP (http://\S+)", line)
        self.http_url = match.group(1) if match else None

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)

    def terminate(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


def _key(database_url: str) -> str:
    engine = make_engine(database_url)
    try:
        return KeyStore(session_factory(engine)).create("operator", "fault test")[0]
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)  # one backend: see the docstring
def test_kill_server_mid_training_then_restart(tmp_path, database_url):
    migrate(database_url)
    key = _key(database_url)
    data = tmp_path / "data"
    refs = route(20)[0]
    server = ServerProcess("serve", data, database_url, {})
    try:
        http = httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {key}"}, timeout=60)
        upload(http, "route", refs)
        job = train(http, "route", techniques=("region_drosonet",), params=SLOW)
        pid = worker_pid(wait_mid_training(http, job["id"]))
        server.kill()
        wait_dead(pid)  # the worker dies with its server (PR_SET_PDEATHSIG / parent check)
    finally:
        server.terminate()
    engine = make_engine(database_url)
    with session_factory(engine)() as session:
        from service.db.models import Job

        assert session.get(Job, job["id"]).status.value == "running"  # nobody left to say otherwise
    engine.dispose()

    server = ServerProcess("serve", data, database_url, {})
    try:
        http = httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {key}"}, timeout=60)
        after = http.get(f"/api/v1/jobs/{job['id']}").json()
        assert after["status"] in ("queued", "running"), after  # recovered at start, not left stuck
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "succeeded" and done["attempts"] == 2, done
        assert http.get("/api/v1/maps/route/versions/1").json()["status"] == "ready"
    finally:
        server.terminate()
    assert_clean_version(data, "route", 1, "ready")


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # one backend: see the docstring
def test_vprloc_worker_runs_jobs_and_survives_kill(tmp_path, database_url):
    """A server without an executor and a separate ``vprloc worker``; kill -9 the worker, start another."""
    migrate(database_url)
    key = _key(database_url)
    data = tmp_path / "data"
    server = ServerProcess("serve", data, database_url, {"VPRLOC_JOBS_EMBEDDED": "0"})
    worker = ServerProcess("worker", data, database_url, {})
    try:
        http = httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {key}"}, timeout=60)
        upload(http, "route", route(20)[0])
        job = train(http, "route", techniques=("region_drosonet",), params=SLOW)
        running = wait_mid_training(http, job["id"])
        host, executor_pid, child = pids_of(running["worker_id"])
        assert executor_pid == worker.process.pid
        worker.kill()
        wait_dead(child)
        worker = ServerProcess("worker", data, database_url, {})
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "succeeded" and done["attempts"] == 2, done
        assert pids_of(done["worker_id"])[1] == worker.process.pid
    finally:
        worker.terminate()
        server.terminate()
    assert_clean_version(data, "route", 1, "ready")


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)  # one backend: see the docstring
def test_graceful_restart_requeues_without_spending_an_attempt(tmp_path, database_url, monkeypatch):
    data = tmp_path / "data"
    with api_server(data, database_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", route(20)[0])
        job = train(http, "route", techniques=("region_drosonet",), params=SLOW, max_attempts=1)
        pid = worker_pid(wait_mid_training(http, job["id"]))
        server.stop()  # SIGTERM-like shutdown: the executor stops its workers and requeues their jobs
        wait_dead(pid)
    engine = make_engine(database_url)
    with session_factory(engine)() as session:
        from service.db.models import Job

        row = session.get(Job, job["id"])  # requeued by the stop (not finished before it), no attempt spent
        assert (row.status.value, row.attempts) == ("queued", 0), (row.status, row.attempts, row.message)
    engine.dispose()
    with api_server(data, database_url, monkeypatch) as server:
        http = client(server)
        done, _ = wait_job(http, job["id"])
        assert done["status"] == "succeeded" and done["attempts"] == 1, done
    assert_clean_version(data, "route", 1, "ready")
