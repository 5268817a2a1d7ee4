"""Issue 22 against a real HTTP server: slow clients, open documents, job ownership, server paths.

- **Case 7** (slow HTTP clients): a request whose headers do not arrive within the header-read
  deadline is cut off; connections beyond the cap are closed at once (the server holds at most the
  cap, whatever clients do); a legitimate request is answered once the slow ones are gone; the
  refusals are logged once per interval, not per connection.
- **Case 5** (server details): a job's params and log tail as clients read them carry no server path
  (no ``queries_dir``/``output_dir``, the data directory nowhere in the answer).
- **Also seen**: an oversize chunked POST to ``/ui/signin`` is 413 (no 500, no traceback);
  ``/openapi.json`` and ``/docs`` need a key; a job is cancelled or deleted only by the key that
  started it or an admin key.
"""
from __future__ import annotations

import logging
import socket

import httpx
import pytest

from service.config import Settings
from service.db.engine import migrate
from service.store import ModelsStore
from tests.security.http_support import big_upload, hog_map
from tests.support.api import TEST_ENV, as_parts, wait_job
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(600)
CAP = 48


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("hostile-http")
    frames = hog_map(data_dir, "route")
    for name in ("raw", "raw-2", "raw-3"):  # untrained versions: each training job makes one ready
        ModelsStore(data_dir).create_version(name, [(f"{i}.png", f) for i, f in enumerate(frames[:4])])
    migrate(f"sqlite:///{data_dir / 'vprloc.sqlite'}")
    mp = pytest.MonkeyPatch()
    for name, value in TEST_ENV.items():
        mp.setenv(name, value)
    settings = Settings(data_dir=data_dir, http_header_timeout_s=1.5, http_max_connections=CAP)
    try:
        with RunningServer(settings) as srv:
            srv.frames = frames
            srv.keys = {name: srv.create_key(scope) for name, scope in
                        (("alice", "operator"), ("bob", "operator"), ("admin", "admin"), ("robot", "robot"))}
            yield srv
    finally:
        mp.undo()


def _http(server, name: str | None) -> httpx.Client:
    headers = {"authorization": f"Bearer {server.keys[name]}"} if name else {}
    return httpx.Client(base_url=server.http_url, headers=headers, timeout=60)


def _port(server) -> int:
    return int(server.http_url.rsplit(":", 1)[1])


def _closed_by_server(sock: socket.socket, timeout: float) -> bool:
    """Whether the server ends this connection within ``timeout`` (EOF or reset)."""
    sock.settimeout(timeout)
    try:
        return sock.recv(1024) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_a_slowloris_request_is_cut_off_at_the_header_deadline(server):
    socks = []
    for _ in range(20):
        s = socket.create_connection(("127.0.0.1", _port(server)))
        s.sendall(b"GET /api/v1/health/live HTTP/1.1\r\nHost: x\r\nX-Slow: ")  # headers never finished
        socks.append(s)
    try:
        for s in socks:
            s.sendall(b"a")  # a byte now and then keeps no connection alive
        assert all(_closed_by_server(s, 60) for s in socks)
        with _http(server, None) as http:
            assert http.get("/api/v1/health/live").status_code == 200
    finally:
        for s in socks:
            s.close()


def test_connections_beyond_the_cap_are_closed_at_once_and_logged_once(server, caplog):
    socks = []
    with caplog.at_level(logging.INFO, logger="vprloc.http"):
        try:
            for _ in range(CAP * 4):  # silent connections: more than the cap
                socks.append(socket.create_connection(("127.0.0.1", _port(server))))
            held = server.call(_count_connections(server))
            assert held <= CAP
            closed = [s for s in socks if _closed_by_server(s, 0.5)]
            assert len(closed) >= CAP * 4 - CAP - 1  # refused ones were closed, their descriptors freed
            # the held ones end at the header deadline; then a legitimate client is served
            assert all(_closed_by_server(s, 60) for s in socks if s not in closed)
            with _http(server, None) as http:
                assert http.get("/api/v1/health/live").status_code == 200
        finally:
            for s in socks:
                s.close()
    capped = [r for r in caplog.records if "the maximum: closing new ones" in r.getMessage()]
    assert 1 <= len(capped) <= 3  # one line per interval, not one per refused connection


async def _count_connections(server) -> int:
    return len(server.ctx.http.server_state.connections)


def test_an_oversize_chunked_sign_in_is_413_without_a_traceback(server, caplog):
    with caplog.at_level(logging.WARNING):
        got = big_upload(server.http_url, 1 << 20, chunked=True, path="/ui/signin",
                         headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert got.status == 413, got.head
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info], \
        [r.getMessage()[:200] for r in caplog.records]


def test_openapi_and_docs_need_a_key(server):
    with _http(server, None) as anonymous:
        for path in ("/openapi.json", "/docs", "/redoc"):
            assert anonymous.get(path).status_code == 401, path
    with _http(server, "robot") as robot:
        assert robot.get("/openapi.json").status_code == 200 and "/api/v1/maps" in robot.get("/openapi.json").text
        assert robot.get("/docs").status_code == 200


def test_only_the_jobs_creator_or_an_admin_cancels_or_deletes_it(server):
    with _http(server, "alice") as alice, _http(server, "bob") as bob, _http(server, "admin") as admin:
        job = alice.post("/api/v1/jobs/train", json={"map": "raw", "techniques": ["hog"]}).json()
        assert job["created_by"] == server.keys["alice"][7:15]
        refused = bob.post(f"/api/v1/jobs/{job['id']}/cancel")
        assert refused.status_code == 403 and "only that key or an admin key" in refused.json()["detail"]
        assert alice.post(f"/api/v1/jobs/{job['id']}/cancel").status_code in (202, 409)  # 409: it already ended
        wait_job(alice, job["id"])
        assert bob.delete(f"/api/v1/jobs/{job['id']}").status_code == 403
        assert alice.get(f"/api/v1/jobs/{job['id']}").status_code == 200  # still there; bob may read it
        assert alice.delete(f"/api/v1/jobs/{job['id']}").status_code == 204
        other = admin.post("/api/v1/jobs/train", json={"map": "raw-2", "techniques": ["hog"]}).json()
        wait_job(admin, other["id"])
        assert alice.delete(f"/api/v1/jobs/{other['id']}").status_code == 403
        assert admin.delete(f"/api/v1/jobs/{other['id']}").status_code == 204
        # an admin may delete any operator's job
        third = bob.post("/api/v1/jobs/train", json={"map": "raw-3", "techniques": ["hog"]}).json()
        wait_job(bob, third["id"])
        assert admin.delete(f"/api/v1/jobs/{third['id']}").status_code == 204


def test_job_params_and_log_tail_show_no_server_path(server):
    with _http(server, "alice") as alice:
        files = [(f"q{i}.png", f) for i, f in enumerate(server.frames[:6])]
        response = alice.post("/api/v1/evaluations", data={"map": "route", "methods": "hog", "tolerance": "1"},
                              files=as_parts(files))
        assert response.status_code == 202, response.text
        job_id = response.json()["job"]["id"]
        done, _ = wait_job(alice, job_id)
        assert done["status"] == "succeeded", done
        texts = [alice.get(f"/api/v1/jobs/{job_id}").text, alice.get(f"/api/v1/evaluations/{job_id}").text,
                 alice.get("/api/v1/jobs").text, alice.get("/api/v1/evaluations").text]
    data_dir = str(server.settings.data_dir.resolve())
    assert "reading the queries" in done["log_tail"]  # the line that named the server's folder
    assert not set(done["params"]) & {"queries_dir", "output_dir", "created_by"}, done["params"]
    for text in texts:
        assert data_dir not in text and str(server.settings.data_dir) not in text and "/tmp/" not in text
