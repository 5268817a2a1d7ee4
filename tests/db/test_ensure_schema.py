"""``vprloc serve`` / ``vprloc worker`` bring an empty or older database to head themselves (under the
migration lock) and refuse, in one line, a schema a newer vprloc wrote."""
from __future__ import annotations

import subprocess
import sys

import pytest
from alembic import command
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from service.db.engine import SchemaTooNew, alembic_config, ensure_schema, make_engine, migrate
from service.db.models import Base

pytest_plugins = ["tests.support.db"]


def test_empty_and_older_schemas_are_migrated_current_ones_left(database_url):
    head = ScriptDirectory.from_config(alembic_config(database_url)).get_current_head()
    assert head is not None and head > "0001"
    assert ensure_schema(database_url) == f"database schema migrated from empty to {head}"
    assert ensure_schema(database_url) is None
    engine = make_engine(database_url)
    try:
        assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
    command.downgrade(alembic_config(database_url), "0001")
    assert ensure_schema(database_url) == f"database schema migrated from 0001 to {head}"


def _stamp_unknown(url: str) -> None:
    migrate(url)
    engine = make_engine(url)
    try:
        with engine.begin() as connection:
            connection.execute(text("UPDATE alembic_version SET version_num = '9999_future'"))
    finally:
        engine.dispose()


def test_a_newer_schema_is_refused(database_url):
    _stamp_unknown(database_url)
    with pytest.raises(SchemaTooNew, match="revision 9999_future, which this vprloc does not know"):
        ensure_schema(database_url)


def test_worker_refuses_a_newer_schema_in_one_line(sqlite_url, tmp_path):
    _stamp_unknown(sqlite_url)
    proc = subprocess.run([sys.executable, "-m", "service.cli", "worker", "--database-url", sqlite_url,
                           "--data-dir", str(tmp_path / "data")], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vprloc: error: the database's schema is at revision 9999_future")


def test_serve_refuses_a_newer_schema_in_one_line(sqlite_url, tmp_path):
    from tests.cli.test_cli_e2e import free_port

    _stamp_unknown(sqlite_url)
    proc = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--database-url", sqlite_url,
                           "--data-dir", str(tmp_path / "data"), "--grpc-port", str(free_port()),
                           "--http-port", str(free_port())], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vprloc: error: the database's schema is at revision 9999_future")
