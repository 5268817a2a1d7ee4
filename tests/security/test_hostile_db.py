"""Issue 22, case 8 (a hung database freezes every robot), against a real server on real PostgreSQL.

The server reaches PostgreSQL through a TCP proxy (:mod:`tests.support.tcp_proxy`) that the test
hangs (forwarding stopped, connections kept: a database process that hangs) or takes down. Then:

- a robot whose key is cached keeps streaming while calls with an uncached key wait for the key
  store; those are answered UNAVAILABLE (gRPC) and 503 (HTTP, dashboard sign-in) within the key
  check's timeout, with one lookup in flight for that key however many calls present it;
- once the database answers again, the same calls succeed, with nothing restarted;
- a lock held on the keys table ends the lookup by PostgreSQL's lock timeout (the connect, statement
  and lock timeouts are set on every serving connection), answered UNAVAILABLE, and recovers;
- also seen: the dashboard sign-in while the database is down is a 503 page, not a 500.
"""
from __future__ import annotations

import threading
import time

import grpc
import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

from service.auth import KeyStore
from service.client import LocalizationClient
from service.config import Settings
from service.db import make_engine, migrate, session_factory
from tests.security import quick_map
from tests.support.server import RunningServer
from tests.support.tcp_proxy import TcpProxy

pytestmark = pytest.mark.timeout(600)


@pytest.fixture
def proxied(postgres_url, tmp_path, monkeypatch):
    """A server whose PostgreSQL is behind a proxy; keys made on the database directly."""
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    monkeypatch.setenv("VPRLOC_DB_LOCK_TIMEOUT_MS", "1500")
    migrate(postgres_url)
    engine = make_engine(postgres_url)
    keys = KeyStore(session_factory(engine))
    made = {name: keys.create(scope, name)[0] for name, scope in
            (("victim", "robot"), ("newcomer", "robot"), ("operator", "operator"), ("later", "robot"))}
    engine.dispose()
    url = make_url(postgres_url)
    proxy = TcpProxy(url.host or "127.0.0.1", url.port or 5432)
    data_dir = tmp_path / "data"
    frames = quick_map(data_dir)[:8]
    settings = Settings(data_dir=data_dir, database_url=url.set(host="127.0.0.1", port=proxy.port)
                        .render_as_string(hide_password=False), key_check_timeout_s=2.0, key_cache_s=60)
    try:
        with RunningServer(settings) as srv:
            srv.keys, srv.frames, srv.proxy, srv.direct_url = made, frames, proxy, postgres_url
            yield srv
    finally:
        proxy.close()


def _stream_in_background(server, key: str, robot: str, stop: threading.Event, answers: list):
    def run():
        with LocalizationClient(server.grpc_target, key) as client, client.session(robot, "route", reset=True) as s:
            i = 0
            while not stop.is_set():
                answer = s.localize(server.frames[i % len(server.frames)])
                answers.append((time.monotonic(), "error" not in answer))
                i += 1
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_hung_database_freezes_no_robot_and_recovers(proxied):
    server = proxied
    stop, answers = threading.Event(), []
    streaming = _stream_in_background(server, server.keys["victim"], "victim", stop, answers)
    try:
        deadline = time.monotonic() + 120
        while len(answers) < 3 and time.monotonic() < deadline:  # the victim's key is checked and cached
            time.sleep(0.05)
        assert len(answers) >= 3
        server.proxy.freeze()
        results: list = []

        def newcomer():
            with LocalizationClient(server.grpc_target, server.keys["newcomer"]) as client:
                try:
                    client.localize_once("new", "route", server.frames[0])
                    results.append("OK")
                except grpc.RpcError as err:
                    results.append((err.code(), err.details()))

        callers = [threading.Thread(target=newcomer) for _ in range(6)]
        before = len(answers)
        for t in callers:
            t.start()
        deadline = time.monotonic() + 30
        while not server.ctx.grpc.auth._checking and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(server.ctx.grpc.auth._checking) == 1  # six calls, one lookup in flight for the key
        with httpx.Client(base_url=server.http_url, timeout=60) as http:
            page = http.get("/api/v1/maps", headers={"authorization": f"Bearer {server.keys['operator']}"})
        for t in callers:
            t.join(60)
        during = len(answers) - before
        assert [r[0] for r in results] == [grpc.StatusCode.UNAVAILABLE] * 6, results
        assert results[0][1].startswith("the database is unavailable: API keys cannot be checked")
        assert page.status_code == 503, page.text
        assert during > 0 and all(ok for _, ok in answers)  # the victim was answered all along
        server.proxy.thaw()
        deadline = time.monotonic() + 60  # recovers by itself: the same calls succeed
        while True:
            results.clear()
            newcomer()
            if results == ["OK"] or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert results == ["OK"], results
        with httpx.Client(base_url=server.http_url, timeout=60) as http:
            assert http.get("/api/v1/maps", headers={"authorization": f"Bearer {server.keys['operator']}"}) \
                .status_code == 200
    finally:
        server.proxy.thaw()
        stop.set()
        streaming.join(60)


def test_a_locked_key_table_is_unavailable_by_the_lock_timeout_and_recovers(proxied):
    server = proxied
    with server.ctx.engine.connect() as connection:  # the serving connections carry the bounds
        assert connection.execute(text("SHOW statement_timeout")).scalar() == "15s"
        assert connection.execute(text("SHOW lock_timeout")).scalar() == "1500ms"
    locker = create_engine(server.direct_url, poolclass=NullPool)
    try:
        with locker.connect() as connection:
            connection.execute(text("BEGIN"))
            connection.execute(text("LOCK TABLE api_keys IN ACCESS EXCLUSIVE MODE"))
            with LocalizationClient(server.grpc_target, server.keys["later"]) as client:
                with pytest.raises(grpc.RpcError) as info:
                    client.localize_once("locked", "route", server.frames[0])
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE, info.value.details()
            connection.execute(text("ROLLBACK"))
        with LocalizationClient(server.grpc_target, server.keys["later"]) as client:
            assert "error" not in client.localize_once("locked", "route", server.frames[0])
    finally:
        locker.dispose()


def test_dashboard_sign_in_is_503_while_the_database_is_down(proxied):
    server = proxied
    server.proxy.down()
    try:
        with httpx.Client(base_url=server.http_url, timeout=60) as http:
            page = http.post("/ui/signin", data={"key": server.keys["operator"]})
        assert page.status_code == 503, page.text[:300]
        assert "database is unavailable" in page.text and "Traceback" not in page.text
    finally:
        server.proxy.up()
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        page = http.post("/ui/signin", data={"key": server.keys["operator"]})
    assert page.status_code == 303  # signed in once the database is back
