"""A delete is seen by every server at once, whichever door it came through (issue 26, "a ghost map").

A real `vprloc serve` process holds a map a robot streams against:

* the local `vprloc map delete` (on the data directory, no server) refuses the version in use exactly as
  `--http` does, naming the session TTL and its value: the server publishes its sessions to the database;
* once the robot's session has ended (TTL) the local delete goes through, and the server stops serving
  the map: it says so once (no traceback every tick of its version watch) and answers NOT_FOUND;
* a map deleted behind the server's back while a stream is open (its folder removed) ends that stream
  with NOT_FOUND at the next frame.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import grpc
import httpx
import pytest

from service.auth import KeyStore
from service.client import LocalizationClient
from service.db import live
from service.db.engine import default_database_url, make_engine, migrate, session_factory
from service.store import ModelsStore
from tests.support import REPO
from tests.support.cli import run_cli
from tests.support.server import build_map, encode_all
from tests.support.waits import wait_for, wait_ready_line

pytestmark = pytest.mark.timeout(900)
TTL_S = 4
WATCH_S = 0.5


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(data dir, a running `vprloc serve` with its output reader, robot key, admin key, query frames),
    shared by the module's tests: the first deletes 'street' and streams on 'alley', the second then
    deletes 'alley' behind the server's back. The techniques do not matter here: hog and sad (no
    training)."""
    data = tmp_path_factory.mktemp("ghost") / "data"
    _, queries = build_map(data, "street", places=30, techniques=("hog", "sad"))
    build_map(data, "alley", places=30, seed=1, techniques=("hog", "sad"))
    url = default_database_url(data)
    migrate(url)
    engine = make_engine(url)
    try:
        keys = KeyStore(session_factory(engine))
        robot, admin = keys.create("robot", "ghost robot")[0], keys.create("admin", "ghost admin")[0]
    finally:
        engine.dispose()
    env = {**os.environ, "PYTHONPATH": str(REPO), "VPRLOC_JOBS_EMBEDDED": "0", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data), "--grpc-port", "0", "--http-port",
         "0", "--session-ttl-s", str(TTL_S), "--version-watch-s", str(WATCH_S),
         "--stream-idle-s", "0"],  # the robot's stream stays open while the CLI runs, however slowly
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        reader, ready = wait_ready_line(proc)
        line = ready.string
        target = re.search(r"gRPC (\S+:\d+)", line).group(1)
        http_url = re.search(r"HTTP (http://\S+:\d+)", line).group(1)
        reader.wait_line(r"ready: \d+ maps loaded", "the maps never loaded")
        yield data, proc, reader, target, http_url, robot, admin, encode_all(queries)
    finally:
        proc.terminate()
        proc.wait(60)


def local_delete(capsys, data, *args) -> subprocess.CompletedProcess:
    """`vprloc map delete ARGS --data-dir DATA`, run in this process (not the server's: it sees the
    server's robots only through the database); no torch import per call."""
    code, out, err = run_cli(capsys, "map", "delete", *args, "--data-dir", data)
    return subprocess.CompletedProcess(["vprloc", "map", "delete", *map(str, args)], code, out, err)


def robots_on(data, map_name: str, version: int) -> list[str]:
    engine = make_engine(default_database_url(data))
    try:
        return live.robots_on(session_factory(engine), map_name, version)
    finally:
        engine.dispose()


def test_a_local_delete_sees_the_servers_robots_and_the_server_drops_a_deleted_map(served, capsys):
    data, proc, reader, target, http_url, robot_key, admin_key, frames = served
    with LocalizationClient(target, robot_key) as client:
        with client.session("robot-1", "street") as session:
            assert "error" not in session.localize(frames[0])
            # the server published the session as it opened: no wait needed, the row is there
            assert robots_on(data, "street", 1) == ["robot-1"]
            local = local_delete(capsys, data, "street")
            assert local.returncode == 1 and local.stdout == "", (local, reader.text()[-3000:])
            lines = local.stderr.strip().splitlines()
            assert len(lines) == 1 and "robot robot-1" in lines[0] and f"{TTL_S:g} s after its last frame" in lines[0]
            assert "VPRLOC_SESSION_TTL_S" in lines[0], lines
            # exactly as through the server's API
            refused = httpx.delete(f"{http_url}/api/v1/maps/street", headers={"authorization": f"Bearer {admin_key}"})
            assert refused.status_code == 409 and "robot robot-1" in refused.text, refused.text
            again = local_delete(capsys, data, "street", "--version", "1")
            assert again.returncode == 1, (again, robots_on(data, "street", 1), reader.text()[-3000:])
            assert "error" not in session.localize(frames[1])  # still served
        # the stream ended; the idle session lives TTL_S more, and a local delete is refused until then
        wait_for(lambda: robots_on(data, "street", 1) == [], "the idle session never ended")
        done = local_delete(capsys, data, "street")
        assert done.returncode == 0 and "deleted map street" in done.stdout, done
        # the server notices (its version watch), says so once, and answers NOT_FOUND
        reader.wait_line(r"map 'street' was deleted from the store", "the server never noticed the delete")
        with pytest.raises(grpc.RpcError) as refused_:
            with client.session("robot-2", "street") as late:
                late.localize(frames[2])
        assert refused_.value.code() == grpc.StatusCode.NOT_FOUND, refused_.value
        # a few more watch ticks: no traceback, no repeated line
        with client.session("robot-3", "alley") as other:  # the other map is unaffected
            for frame in frames[:3]:
                assert "error" not in other.localize(frame)
        reader.wait_line(r"stream closed", "the alley stream never closed")
    text = reader.text()
    assert text.count("map 'street' was deleted from the store") == 1, text[-3000:]
    assert "Traceback" not in text and "MapNotFound" not in text.replace("map 'street' was deleted", ""), text[-3000:]


def test_a_stream_on_a_map_deleted_behind_the_servers_back_ends_not_found(served):
    data, proc, reader, target, http_url, robot_key, _, frames = served
    with LocalizationClient(target, robot_key) as client:
        with client.session("robot-9", "alley") as session:
            assert "error" not in session.localize(frames[0])
            shutil.rmtree(ModelsStore(data)._maps / "alley")  # behind every door: no check can see it
            reader.wait_line(r"map 'alley' was deleted from the store", "the server never noticed the delete")
            with pytest.raises(grpc.RpcError) as ended:
                session.localize(frames[1])
            assert ended.value.code() == grpc.StatusCode.NOT_FOUND and "alley" in ended.value.details()
    assert "Traceback" not in reader.text()

