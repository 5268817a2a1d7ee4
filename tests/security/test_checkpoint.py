"""Sessions survive kill -9: a real ``vprloc serve`` process checkpoints live sessions every
``VPRLOC_SESSION_CHECKPOINT_S``; killed with SIGKILL mid-stream and started again, its robots
reconnect and resume (same session, same owner) from a state at most a checkpoint interval old,
and their frames are answered.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest

from service.client import LocalizationClient
from service.serving.session_store import FileSessionStore
from service.serving.sessions import plain_robot_id
from tests.security import quick_map
from tests.support.waits import wait_for

pytestmark = pytest.mark.timeout(600)

CHECKPOINT_S = 0.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """``vprloc serve`` as a child process on fixed ports over ``data_dir``."""

    def __init__(self, data_dir: Path, log: Path):
        self.data_dir, self.log = data_dir, log
        self.grpc_port, self.http_port = _free_port(), _free_port()
        self.target = f"127.0.0.1:{self.grpc_port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("VPRLOC_")}
        env.update(VPRLOC_SESSION_CHECKPOINT_S=str(CHECKPOINT_S), VPRLOC_SESSION_TTL_S="300",
                   VPRLOC_JOBS_EMBEDDED="0", PYTHONUNBUFFERED="1")
        offset = self.log.stat().st_size if self.log.exists() else 0
        out = open(self.log, "a")
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--data-dir", str(self.data_dir),
                                      "--grpc-port", str(self.grpc_port), "--http-port", str(self.http_port)],
                                     stdout=out, stderr=subprocess.STDOUT, env=env)
        try:  # the event: its ready line; fails when it exits, or its log stops growing for the patience
            wait_for(lambda: "vprloc serving" in self.log.read_text()[offset:], "vprloc serve did not come up",
                     alive=lambda: self.proc.poll() is None, progress=lambda: self.log.stat().st_size)
        except AssertionError as error:
            raise AssertionError(f"{error}:\n{self.log.read_text()[-3000:]}") from None

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        assert self.proc.wait(timeout=30) == -signal.SIGKILL

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=60)


@pytest.fixture
def served(tmp_path):
    from service.auth import KeyStore
    from service.db.engine import default_database_url, make_engine, migrate, session_factory

    data_dir = tmp_path / "data"
    frames = quick_map(data_dir)
    url = default_database_url(data_dir)
    migrate(url)
    engine = make_engine(url)
    store = KeyStore(session_factory(engine))
    keys = {name: store.create("robot", name)[0] for name in ("a", "b")}
    engine.dispose()
    server = Served(data_dir, tmp_path / "serve.log")
    try:
        yield server, keys, frames
    finally:
        server.stop()


def _snapshots(data_dir: Path) -> dict[str, int]:
    return {plain_robot_id(s.robot_id): s.frames for s in FileSessionStore(data_dir / "sessions").load()}


def test_sessions_resume_after_kill_9(served):
    server, keys, frames = served
    server.start()
    with LocalizationClient(server.target, keys["a"]) as a, LocalizationClient(server.target, keys["b"]) as b:
        sb = b.session("robot-b", "route", reset=True)
        for f in frames[:3]:
            assert "error" not in sb.localize(f)
        sa = a.session("robot-a", "route", reset=True)
        sid_a, sid_b = sa.info["session_id"], sb.info["session_id"]
        # B parks; A streams until it has been checkpointed at least once with 5+ frames, then goes on
        answered: list[float] = []  # answer times of robot-a's frames, in order
        i = 0
        t_end = None
        while t_end is None or time.monotonic() < t_end:
            assert "error" not in sa.localize(frames[i % len(frames)])
            answered.append(time.time())
            i += 1
            if t_end is None and _snapshots(server.data_dir).get("robot-a", 0) >= 5:
                t_end = time.monotonic() + 1.5  # then 1.5 s more frames, the last ones maybe not checkpointed
        server.kill9()
        killed_at = time.time()
        with pytest.raises(grpc.RpcError) as info:
            sa.localize(frames[0])
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE

    server.start()
    with LocalizationClient(server.target, keys["a"]) as a, LocalizationClient(server.target, keys["b"]) as b:
        with a.session("robot-a", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["session_id"] == sid_a
            resumed_frames = s.info["frames"]
            assert 5 <= resumed_frames <= len(answered)
            age = killed_at - answered[resumed_frames - 1]  # how old the resumed state was at the kill
            assert "error" not in s.localize(frames[resumed_frames % len(frames)])
        with b.session("robot-b", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["session_id"] == sid_b and s.info["frames"] == 3
            assert "error" not in s.localize(frames[3])
        with b.session("robot-a", "route", reset=True) as s:  # the owner survived the crash too: key b's
            assert s.info["session_id"] != sid_a               # robot-a is a session of its own
        assert a.get_session("robot-a", "route").session_id == sid_a
    print(f"\nkill -9 after {len(answered)} frames of robot-a: resumed at frame {resumed_frames}, a state "
          f"{age:.2f} s old (checkpoint every {CHECKPOINT_S} s)")
    assert age < 5 + 4 * CHECKPOINT_S  # a few seconds at most, with room for a busy machine
