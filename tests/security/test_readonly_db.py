"""The read path survives a read-only or full database (issue 11 item 6), for real.

Three databases that refuse writes after the keys exist: a SQLite file opened read-only, a SQLite file
on a full filesystem (a 4 MB tmpfs filled up; needs root to mount, skipped otherwise) and a PostgreSQL
database switched to ``default_transaction_read_only`` (its sessions cut, as a failover to a read-only
replica would). Each time a key that was never used localizes a frame over gRPC and another lists
the maps over HTTP: both answer, the failed ``last_used_at`` write is logged, and a route that must
write is answered 503 with an error id instead of a raw database error.
"""
from __future__ import annotations

import logging
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import grpc
import httpx
import pytest
from sqlalchemy import create_engine, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

from service.auth import KeyStore
from service.client import LocalizationClient
from service.config import Settings
from service.db import make_engine, migrate, session_factory
from service.db.models import ApiKey
from service.errors import ERROR_ID_KEY
from service.store import ModelsStore
from tests.security.http_support import hog_map
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(300)


@pytest.fixture
def data_dir(tmp_path, monkeypatch) -> Path:
    """A models store with a trained map ``route`` and an untrained version ``raw``; no job executor
    (jobs need a writable database)."""
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    data = tmp_path / "data"
    data.mkdir()
    frames = hog_map(data, "route")
    ModelsStore(data).create_version("raw", [(f"{i}.png", f) for i, f in enumerate(frames[:4])])
    return data


def create_keys(database_url: str) -> tuple[str, str]:
    engine = make_engine(database_url)
    try:
        keys = KeyStore(session_factory(engine))
        return keys.create("robot", "robot never used")[0], keys.create("operator", "operator never used")[0]
    finally:
        engine.dispose()


def last_used(database_url: str) -> list:
    engine = create_engine(make_url(database_url), poolclass=NullPool)
    try:
        with engine.connect() as connection:
            return list(connection.execute(select(ApiKey.last_used_at)).scalars())
    finally:
        engine.dispose()


def assert_the_read_path_answers(server: RunningServer, robot: str, operator: str, caplog) -> None:
    frame = ModelsStore(server.settings.data_dir).reference_paths("route", 1)[5].read_bytes()  # place 5 itself
    with caplog.at_level(logging.WARNING):
        with LocalizationClient(server.grpc_target, robot) as client:
            with client.session("r1", "route", method="single", techniques=["hog"]) as session:
                answer = session.localize(frame)
        with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {operator}"},
                          timeout=60) as http:
            maps = http.get("/api/v1/maps")
            write = http.post("/api/v1/jobs/train", json={"map": "raw", "techniques": ["hog"]})
    assert "error" not in answer and answer["place_index"] == 5, answer
    assert maps.status_code == 200 and [m["name"] for m in maps.json()["maps"]] == ["raw", "route"], maps.text
    failed = [r for r in caplog.records if "could not record the use of API key" in r.getMessage()]
    assert len(failed) >= 2, "the last_used_at writes did not fail: the database was not read-only"
    assert write.status_code == 503, write.text  # a write is refused cleanly, with an id for the log
    body = write.json()
    assert body["detail"].startswith("the database is unavailable, full or read-only")
    assert body["error_id"] == write.headers[ERROR_ID_KEY]
    assert "sqlite3" not in write.text and "psycopg" not in write.text


def test_a_read_only_sqlite_file(data_dir, tmp_path, caplog):
    path = tmp_path / "vprloc.sqlite"
    url = f"sqlite:///{path}"
    migrate(url)
    robot, operator = create_keys(url)
    read_only = f"sqlite:///file:{path}?mode=ro&uri=true"
    with RunningServer(Settings(data_dir=data_dir, database_url=read_only)) as server:
        assert_the_read_path_answers(server, robot, operator, caplog)
    assert last_used(url) == [None, None]


@contextmanager
def small_filesystem(folder: Path, size: str = "4m") -> Iterator[Path]:
    folder.mkdir()
    if shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root): the full-disk case is covered on machines that can")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def fill(disk: Path) -> None:
    subprocess.run(["dd", "if=/dev/zero", f"of={disk / 'filler'}", "bs=64k"], capture_output=True)
    assert shutil.disk_usage(disk).free < 64 * 1024


def test_a_sqlite_file_on_a_disk_that_fills_up(data_dir, tmp_path, caplog):
    with small_filesystem(tmp_path / "disk") as disk:
        url = f"sqlite:///{disk / 'vprloc.sqlite'}"
        migrate(url)
        robot, operator = create_keys(url)
        with RunningServer(Settings(data_dir=data_dir, database_url=url)) as server:
            assert server.ctx.keys.verify("vprloc_" + "Q" * 43) is None  # the server's connection is open
            engine = create_engine(url, poolclass=NullPool)
            with engine.connect() as connection:  # an empty WAL: the next write needs new disk blocks
                connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            engine.dispose()
            fill(disk)
            assert_the_read_path_answers(server, robot, operator, caplog)
        assert last_used(url) == [None, None]


def test_a_database_that_cannot_be_read_is_unavailable_with_an_error_id(data_dir, tmp_path, caplog):
    """SQLite cannot open a WAL database on a full disk (it needs its shared-memory file): no key can
    be checked, and both doors say so with the table's answer, not a raw exception."""
    with small_filesystem(tmp_path / "disk") as disk:
        url = f"sqlite:///{disk / 'vprloc.sqlite'}"
        migrate(url)
        robot, operator = create_keys(url)
        fill(disk)
        with RunningServer(Settings(data_dir=data_dir, database_url=url)) as server:
            with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
                with LocalizationClient(server.grpc_target, robot) as client:
                    with pytest.raises(grpc.RpcError) as info:
                        client.session("r1", "route")
                response = httpx.get(f"{server.http_url}/api/v1/maps", headers={"authorization": f"Bearer {operator}"})
    err = info.value
    assert err.code() == grpc.StatusCode.UNAVAILABLE, err
    assert err.details().startswith("the database is unavailable") and "sqlite" not in err.details()
    assert response.status_code == 503 and response.json()["error_id"] == response.headers[ERROR_ID_KEY]
    ids = (dict(err.trailing_metadata())[ERROR_ID_KEY], response.json()["error_id"])
    assert all(any(i in r.getMessage() for r in caplog.records) for i in ids)


def test_a_postgresql_database_made_read_only(data_dir, postgres_url, caplog):
    migrate(postgres_url)
    name = make_url(postgres_url).database
    admin = create_engine(make_url(postgres_url), poolclass=NullPool, isolation_level="AUTOCOMMIT")
    try:
        with RunningServer(Settings(data_dir=data_dir, database_url=postgres_url)) as server:
            robot, operator = server.create_key("robot"), server.create_key("operator")
            with admin.connect() as connection:  # the fixture drops the database afterwards
                connection.execute(text(f'ALTER DATABASE "{name}" SET default_transaction_read_only = on'))
                connection.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                        "WHERE datname = :name AND pid <> pg_backend_pid()"), {"name": name})
            assert_the_read_path_answers(server, robot, operator, caplog)
        assert last_used(postgres_url) == [None, None]
    finally:
        admin.dispose()
