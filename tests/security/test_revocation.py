"""Revocation that bites: a revoked key's open streams end with UNAUTHENTICATED within the key
cache's TTL (here 1 s), whether they are sending frames or waiting; revoked through the real
``vprloc keys revoke`` (over the admin HTTP route, and on the database directly) while the server runs.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import grpc
import pytest

from service.auth import key_prefix
from service.client import LocalizationClient
from service.config import Settings
from tests.security import quick_map
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(600)

KEY_CACHE_S = 1.0
VPRLOC = [sys.executable, "-m", "service.cli"]


def vprloc(*args) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VPRLOC_")}
    return subprocess.run([*VPRLOC, *map(str, args)], capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    frames = quick_map(data_dir)[:6]
    settings = Settings(data_dir=data_dir, key_cache_s=KEY_CACHE_S, stream_idle_s=0)
    with RunningServer(settings) as srv:
        srv.frames = frames
        srv.admin = srv.create_key("admin")
        yield srv


def _stream_until_refused(session, frames, timeout=60.0) -> tuple[grpc.RpcError, float]:
    """Localize frames until the server ends the stream; (error, wall-clock time it came)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            answer = session.localize(frames[0])
        except grpc.RpcError as err:
            return err, time.time()
        assert "error" not in answer
    raise AssertionError(f"the stream still answered {timeout} s after the revocation")


@pytest.mark.parametrize("how", ["http", "database"])
def test_revoking_a_key_ends_its_open_streams_within_the_cache_ttl(server, how):
    frames = server.frames
    robot, bystander = server.create_key("robot"), server.create_key("robot")
    with LocalizationClient(server.grpc_target, robot) as c, LocalizationClient(server.grpc_target, bystander) as other:
        streaming = c.session(f"r-{how}", "route", reset=True)
        waiting = c.session(f"w-{how}", "route", reset=True)  # open, sending nothing
        other_stream = other.session(f"o-{how}", "route", reset=True)
        for s in (streaming, other_stream):
            assert "error" not in s.localize(frames[0])
        if how == "http":
            proc = vprloc("keys", "revoke", "--http", server.http_url, "--key", server.admin, "--", key_prefix(robot))
        else:
            proc = vprloc("keys", "revoke", "--data-dir", server.settings.data_dir, "--", key_prefix(robot))
        assert proc.returncode == 0, proc.stderr
        assert f"revoked robot key {key_prefix(robot)}" in proc.stdout
        err, ended_at = _stream_until_refused(streaming, frames)
        took = ended_at - server.ctx.keys.info(robot).revoked_at.timestamp()  # from the revocation's own time
        assert err.code() == grpc.StatusCode.UNAUTHENTICATED, (err.code(), err.details())
        assert err.details() == f"API key {key_prefix(robot)} was revoked: stream closed"
        with pytest.raises(grpc.RpcError) as info:
            waiting.receive()
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        print(f"\nrevoked via {how}: the open stream ended {took:.2f} s after the revocation (key cache "
              f"{KEY_CACHE_S} s)")
        assert took < 10 * KEY_CACHE_S  # seconds, not minutes (1 s TTL; 10x room for a busy machine)
        # new calls with the key are refused; the other key's stream never noticed
        with pytest.raises(grpc.RpcError) as info:
            c.session(f"r2-{how}", "route")
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert "error" not in other_stream.localize(frames[1])
        other_stream.close()


def test_revoking_twice_and_unknown_prefixes(server):
    robot = server.create_key("robot")
    prefix = key_prefix(robot)
    assert vprloc("keys", "revoke", "--data-dir", server.settings.data_dir, "--", prefix).returncode == 0
    again = vprloc("keys", "revoke", "--http", server.http_url, "--key", server.admin, "--", prefix)
    assert again.returncode == 0 and "was already revoked at" in again.stdout
    for args in (["zzzzzzzz", "--data-dir", server.settings.data_dir],
                 ["zzzzzzzz", "--http", server.http_url, "--key", server.admin]):
        proc = vprloc("keys", "revoke", *args)
        assert proc.returncode == 1  # a runtime failure (no such key), not a usage error
        assert proc.stderr.strip().splitlines()[-1].startswith("vprloc: error:") and "zzzzzzzz" in proc.stderr
    bad = vprloc("keys", "revoke", "short", "--data-dir", server.settings.data_dir)
    assert bad.returncode == 2 and "8 URL-safe base64 characters" in bad.stderr
