"""The database layer on SQLite and PostgreSQL: migrations, models against migrations, engine settings.

Tests taking ``database_url`` or ``migrated_database_url`` run once per backend; the PostgreSQL run
uses a throwaway database and is skipped, saying why, when PostgreSQL is unreachable.
"""
from __future__ import annotations

import io
import os
import subprocess
import sys
from collections.abc import Iterator
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, MetaData, String, inspect, select, text
from sqlalchemy.exc import IntegrityError, StatementError

import service
from service.db import (
    DATABASE_URL_ENV,
    MIGRATIONS_DIR,
    ApiKey,
    Base,
    Evaluation,
    Job,
    JobKind,
    JobStatus,
    Map,
    MapVersion,
    MapVersionStatus,
    Scope,
    alembic_config,
    default_database_url,
    make_engine,
    migrate,
    normalize_url,
    resolve_database_url,
    session_factory,
)
from service.db.engine import SQLITE_BUSY_TIMEOUT_MS
from tests.support import REPO

# The database fixtures (sqlite_url, postgres_url, database_url, ...); harmless if conftest loads them too.
pytest_plugins = ["tests.support.db"]



@pytest.fixture
def engine(migrated_database_url: str) -> Iterator[Engine]:
    """An engine on a migrated database of each backend."""
    engine = make_engine(migrated_database_url)
    yield engine
    engine.dispose()


def _current_revision(url: str) -> str | None:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def _table_names(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def _schema_differences(engine: Engine, metadata: MetaData) -> list:
    with engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        return compare_metadata(context, metadata)


# --- migrations ---------------------------------------------------------------------------------


def test_every_migration_up_and_down(database_url: str) -> None:
    """Walk the history one revision at a time to head, back down to base, and up again."""
    config = alembic_config(database_url)
    revisions = list(reversed(list(ScriptDirectory.from_config(config).walk_revisions())))
    assert revisions, "no migrations found"
    assert revisions[0].down_revision is None

    for revision in revisions:
        command.upgrade(config, revision.revision)
        assert _current_revision(database_url) == revision.revision
    assert _table_names(database_url) == set(Base.metadata.tables)

    for revision in reversed(revisions):
        command.downgrade(config, "-1")
        assert _current_revision(database_url) == revision.down_revision
    assert _table_names(database_url) == set()

    command.upgrade(config, "head")
    assert _table_names(database_url) == set(Base.metadata.tables)


def test_migrate_is_idempotent(database_url: str) -> None:
    migrate(database_url)
    migrate(database_url)
    head = ScriptDirectory.from_config(alembic_config(database_url)).get_current_head()
    assert _current_revision(database_url) == head


def test_concurrent_migrate_calls_wait_for_each_other(database_url: str) -> None:
    """Two processes migrating a fresh database at once (a server and a worker starting) both succeed."""
    code = "import sys; from service.db import migrate; migrate(sys.argv[1])"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    processes = [
        subprocess.Popen(
            [sys.executable, "-c", code, database_url], env=env, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    for process in processes:
        _, stderr = process.communicate(timeout=120)
        assert process.returncode == 0, stderr
    assert _table_names(database_url) == set(Base.metadata.tables)


def test_models_match_migrations(engine: Engine) -> None:
    """Alembic's autogenerate finds nothing to change between the migrated schema and the models."""
    assert _schema_differences(engine, Base.metadata) == []


def test_schema_comparison_sees_a_difference(engine: Engine) -> None:
    """The comparison above is live: a model change it should catch is caught."""
    changed = MetaData()
    for table in Base.metadata.tables.values():
        table.to_metadata(changed)
    changed.tables["jobs"].c["stage"].type = String(50)  # VARCHAR(200) in the migration
    differences = _schema_differences(engine, changed)
    assert any("stage" in repr(difference) for difference in differences), differences


def test_constraint_and_index_names_match(engine: Engine) -> None:
    """Every named constraint and index is in the database under the models' name.

    Autogenerate does not compare CHECK constraints, nor always names, so compare them here.
    """
    inspector = inspect(engine)
    for table in Base.metadata.sorted_tables:
        expected = {constraint.name for constraint in table.constraints}
        expected |= {index.name for index in table.indexes}
        found = {inspector.get_pk_constraint(table.name)["name"]}
        found |= {fk["name"] for fk in inspector.get_foreign_keys(table.name)}
        found |= {uq["name"] for uq in inspector.get_unique_constraints(table.name)}
        found |= {ck["name"] for ck in inspector.get_check_constraints(table.name)}
        found |= {ix["name"] for ix in inspector.get_indexes(table.name)}
        if engine.dialect.name == "sqlite" and table.kwargs.get("sqlite_autoincrement"):
            # AUTOINCREMENT needs the column's own PRIMARY KEY clause, which SQLite cannot name
            expected.discard(table.primary_key.name)
            found.discard(None)
        assert found == expected, table.name


def test_alembic_command_line_with_x_url(sqlite_url: str) -> None:
    """`alembic -x url=... upgrade head` from the repository uses alembic.ini and migrations/."""
    result = subprocess.run(
        [sys.executable, "-m", "alembic", "-x", f"url={sqlite_url}", "upgrade", "head"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert _table_names(sqlite_url) == set(Base.metadata.tables)


@pytest.mark.parametrize("url", ["sqlite:///unused.sqlite", "postgresql+psycopg://user@host/db"])
def test_offline_sql_renders(url: str) -> None:
    """`alembic upgrade head --sql` prints the DDL without a database."""
    config = alembic_config(url)
    config.output_buffer = io.StringIO()
    command.upgrade(config, "head", sql=True)
    sql = config.output_buffer.getvalue()
    assert "CREATE TABLE jobs" in sql and "CREATE UNIQUE INDEX ix_api_keys_prefix" in sql


def test_migrations_directory_is_found_next_to_the_package() -> None:
    assert MIGRATIONS_DIR == Path(service.__file__).resolve().parents[1] / "migrations"
    assert (MIGRATIONS_DIR / "env.py").is_file()
    assert (REPO / "alembic.ini").is_file()


# --- engine settings -----------------------------------------------------------------------------


def test_sqlite_uses_wal_and_enforces_foreign_keys(sqlite_url: str) -> None:
    migrate(sqlite_url)
    engine = make_engine(sqlite_url)
    try:
        with engine.connect() as first, engine.connect() as second:  # every connection, not just one
            for connection in (first, second):
                assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
                assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
                assert connection.exec_driver_sql("PRAGMA busy_timeout").scalar() == SQLITE_BUSY_TIMEOUT_MS
        with session_factory(engine)() as session:
            session.add(MapVersion(map_id=12345, version=1))  # no such map
            with pytest.raises(IntegrityError, match="FOREIGN KEY"):
                session.commit()
    finally:
        engine.dispose()


def test_sqlite_database_folder_is_created(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'new' / 'dir' / 'vprloc.sqlite'}"
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            connection.exec_driver_sql("SELECT 1")
    finally:
        engine.dispose()
    assert (tmp_path / "new" / "dir" / "vprloc.sqlite").is_file()


def test_database_url_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(DATABASE_URL_ENV, raising=False)
    default = resolve_database_url(data_dir=tmp_path)
    assert default == default_database_url(tmp_path) == f"sqlite:///{tmp_path.resolve() / 'vprloc.sqlite'}"
    monkeypatch.setenv(DATABASE_URL_ENV, "postgresql+psycopg://env/db")
    assert resolve_database_url(data_dir=tmp_path) == "postgresql+psycopg://env/db"
    assert resolve_database_url("sqlite:///explicit.sqlite", data_dir=tmp_path) == "sqlite:///explicit.sqlite"


@pytest.mark.parametrize("url", ["postgres://u@h/d", "postgresql://u@h/d", "postgresql+psycopg://u@h/d"])
def test_postgresql_urls_use_psycopg3(url: str) -> None:
    assert normalize_url(url).drivername == "postgresql+psycopg"


def test_unsupported_database_is_refused() -> None:
    with pytest.raises(ValueError, match="unsupported database 'mysql"):
        make_engine("mysql://u@h/d")


# --- models on both backends ---------------------------------------------------------------------


def _map_with_version_job_and_evaluation(engine: Engine) -> None:
    with session_factory(engine)() as session, session.begin():
        map_ = Map(name="campus", versions=[MapVersion(version=1, n_places=300, techniques=["hog"])])
        session.add(map_)
        session.flush()
        version = map_.versions[0]
        job = Job(kind=JobKind.EVALUATE, map_version_id=version.id, params={"methods": ["hog"]})
        session.add(job)
        session.flush()
        session.add(
            Evaluation(job_id=job.id, map_version_id=version.id, methods=["hog"], results={"hog": {}})
        )


def test_defaults_enums_json_and_utc_round_trip(engine: Engine) -> None:
    _map_with_version_job_and_evaluation(engine)
    with session_factory(engine)() as session:
        job = session.scalars(select(Job)).one()
        assert job.status is JobStatus.QUEUED and job.kind is JobKind.EVALUATE
        assert (job.progress, job.attempts, job.max_attempts, job.cancel_requested) == (0.0, 0, 3, False)
        assert job.params == {"methods": ["hog"]}
        assert job.created_at.tzinfo == timezone.utc
        assert abs(datetime.now(timezone.utc) - job.created_at) < timedelta(minutes=1)
        version = session.scalars(select(MapVersion)).one()
        assert version.status is MapVersionStatus.CREATED and version.techniques == ["hog"]
        # a stored enum is its value, not its Python name
        assert session.execute(text("SELECT status FROM jobs")).scalar() == "queued"


def test_server_defaults_fill_rows_inserted_without_the_orm(engine: Engine) -> None:
    with engine.begin() as connection:
        connection.execute(text("INSERT INTO maps (name) VALUES ('raw')"))
    with session_factory(engine)() as session:
        map_ = session.scalars(select(Map)).one()
        assert map_.description == "" and map_.created_at.tzinfo == timezone.utc


def test_naive_datetimes_are_refused(engine: Engine) -> None:
    with session_factory(engine)() as session:
        session.add(Map(name="naive", created_at=datetime(2025, 1, 1)))
        with pytest.raises(StatementError, match="naive datetime"):
            session.commit()


@pytest.mark.parametrize(
    "statement",
    [
        "INSERT INTO maps (id, name) VALUES (1, 'a'), (2, 'a')",  # unique name
        "INSERT INTO api_keys (prefix, hash, scope, name) VALUES ('abcdefgh', 'x', 'root', 'n')",
        "INSERT INTO jobs (kind, params, progress) VALUES ('train', '{}', 1.5)",
        "INSERT INTO jobs (kind, params, status) VALUES ('train', '{}', 'paused')",
        "INSERT INTO map_versions (map_id, version, techniques) VALUES (999, 1, '[]')",  # no such map
    ],
    ids=["unique map name", "scope check", "progress range", "status check", "foreign key"],
)
def test_constraints_are_enforced(engine: Engine, statement: str) -> None:
    with pytest.raises(IntegrityError):
        with engine.begin() as connection:
            connection.execute(text(statement))


def test_deleting_a_map_cascades_and_keeps_job_history(engine: Engine) -> None:
    """Versions and evaluations go with their map; jobs stay, with no version."""
    _map_with_version_job_and_evaluation(engine)
    with engine.begin() as connection:
        connection.execute(text("DELETE FROM maps"))
    with session_factory(engine)() as session:
        assert session.scalars(select(MapVersion)).all() == []
        assert session.scalars(select(Evaluation)).all() == []
        assert session.scalars(select(Job)).one().map_version_id is None


def test_api_key_prefix_is_unique(engine: Engine) -> None:
    with session_factory(engine)() as session:
        session.add_all(
            [ApiKey(prefix="abcdefgh", hash="1" * 64, scope=Scope.ROBOT, name=f"k{i}") for i in range(2)]
        )
        with pytest.raises(IntegrityError):
            session.commit()


def test_job_ids_are_never_reused(db_sessions) -> None:
    """A deleted job's id is not handed to the next job (SQLite: AUTOINCREMENT, migration 0004), so
    /ui/jobs/<id> never shows another job later."""
    from service.db.models import Job, JobKind

    with db_sessions() as session, session.begin():
        first, second = Job(kind=JobKind.TRAIN, params={}), Job(kind=JobKind.TRAIN, params={})
        session.add_all([first, second])
    with db_sessions() as session, session.begin():
        session.delete(session.get(Job, second.id))
    with db_sessions() as session, session.begin():
        third = Job(kind=JobKind.TRAIN, params={})
        session.add(third)
    assert third.id > second.id > first.id


def test_job_ids_of_an_old_sqlite_database_are_not_reused_after_the_upgrade(sqlite_url) -> None:
    """A database made before 0004 keeps its jobs (ids, rows) and, from then on, never reuses an id."""
    from alembic import command
    from sqlalchemy import text

    config = alembic_config(sqlite_url)
    command.upgrade(config, "0003")
    engine = make_engine(sqlite_url)
    try:
        with engine.begin() as connection:
            for _ in range(3):
                connection.execute(text("INSERT INTO jobs (kind, status, params) VALUES ('train', 'queued', '{}')"))
            connection.execute(text("DELETE FROM jobs WHERE id = 3"))
        command.upgrade(config, "head")
        with engine.begin() as connection:
            assert [r[0] for r in connection.execute(text("SELECT id FROM jobs ORDER BY id"))] == [1, 2]
            connection.execute(text("INSERT INTO jobs (kind, status, params) VALUES ('train', 'queued', '{}')"))
            connection.execute(text("DELETE FROM jobs WHERE id = 3"))
            connection.execute(text("INSERT INTO jobs (kind, status, params) VALUES ('train', 'queued', '{}')"))
            assert [r[0] for r in connection.execute(text("SELECT id FROM jobs ORDER BY id"))] == [1, 2, 4]
            sql = connection.execute(text("SELECT sql FROM sqlite_master WHERE name = 'jobs'")).scalar()
            assert "AUTOINCREMENT" in sql
    finally:
        engine.dispose()
