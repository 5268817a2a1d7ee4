"""Engines, sessions and migrations for SQLite (the embedded default) and PostgreSQL.

The database URL, in order of precedence (:func:`resolve_database_url`):

1. an explicit URL (``--database-url``, a setting, a test fixture);
2. the ``VPRLOC_DATABASE_URL`` environment variable;
3. the embedded default, a SQLite file ``<data_dir>/vprloc.sqlite`` next to the models store.

SQLite connections get ``foreign_keys=ON`` (SQLite leaves foreign keys unenforced unless asked,
per connection), WAL journaling (readers do not block the writer, so the dashboard can read while
a worker writes progress) and a busy timeout (a writer waits for the lock instead of failing at
once). Keep the file on a local disk: WAL needs shared memory and does not work over a network
file system. For several nodes use PostgreSQL: ``postgresql+psycopg://user:pass@host/db``
(psycopg 3; plain ``postgresql://`` and ``postgres://`` URLs are read as psycopg 3 too).

Migrations are Alembic scripts in the repository's top-level ``migrations/`` folder. :func:`migrate`
finds it next to the ``service`` package (``Path(service.__file__).parents[1] / "migrations"``),
which is the repository in a source checkout and in an editable install (``pip install -e .``).
A plain wheel install does not carry ``migrations/``; :func:`migrate` then says so. From a shell,
``vprloc migrate`` or ``alembic upgrade head`` (run in the repository) do the same.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

import service

#: Environment variable that names the database when no explicit URL is given.
DATABASE_URL_ENV = "VPRLOC_DATABASE_URL"
#: File name of the embedded SQLite database inside the data directory.
SQLITE_FILENAME = "vprloc.sqlite"
#: How long a SQLite connection waits for another connection's write lock before failing.
SQLITE_BUSY_TIMEOUT_MS = 30_000
#: The Alembic scripts: ``<repository>/migrations`` (see the module docstring).
MIGRATIONS_DIR = Path(service.__file__).resolve().parents[1] / "migrations"

PathLike = str | os.PathLike[str]

#: PostgreSQL bounds, so a database that hangs costs a caller seconds, never forever (each can be
#: changed with ``VPRLOC_DB_<NAME>``): connecting (libpq's ``connect_timeout``), one statement
#: (``statement_timeout``, and ``lock_timeout`` for a row or table lock held elsewhere), data sent
#: and not acknowledged (``tcp_user_timeout``: a peer gone from the network), and TCP keepalives.
PG_CONNECT_TIMEOUT_S = 5
PG_STATEMENT_TIMEOUT_MS = 15_000
PG_LOCK_TIMEOUT_MS = 5_000
PG_TCP_USER_TIMEOUT_MS = 10_000
#: How long a caller waits for a free pooled connection.
POOL_TIMEOUT_S = 10.0


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(f"VPRLOC_DB_{name}", default))
    except ValueError:
        raise ValueError(f"VPRLOC_DB_{name} must be an integer, got {os.environ[f'VPRLOC_DB_{name}']!r}") from None


def postgres_timeouts() -> dict[str, Any]:
    """psycopg connection arguments bounding every wait on PostgreSQL (see the constants above)."""
    statement = _env_int("STATEMENT_TIMEOUT_MS", PG_STATEMENT_TIMEOUT_MS)
    lock = _env_int("LOCK_TIMEOUT_MS", PG_LOCK_TIMEOUT_MS)
    return {
        "connect_timeout": _env_int("CONNECT_TIMEOUT_S", PG_CONNECT_TIMEOUT_S),
        "options": f"-c statement_timeout={statement} -c lock_timeout={lock}",
        "tcp_user_timeout": _env_int("TCP_USER_TIMEOUT_MS", PG_TCP_USER_TIMEOUT_MS),
        "keepalives": 1, "keepalives_idle": 10, "keepalives_interval": 3, "keepalives_count": 3,
    }


def default_database_url(data_dir: PathLike) -> str:
    """The embedded default: ``sqlite:///<data_dir>/vprloc.sqlite`` with an absolute path.

    The path is made absolute so that worker processes started from another directory open the
    same file.
    """
    return f"sqlite:///{Path(data_dir).resolve() / SQLITE_FILENAME}"


def resolve_database_url(url: str | None = None, *, data_dir: PathLike = "models_store") -> str:
    """The URL to use: ``url`` if given, else ``$VPRLOC_DATABASE_URL``, else the SQLite default."""
    return url or os.environ.get(DATABASE_URL_ENV) or default_database_url(data_dir)


def normalize_url(url: str | URL) -> URL:
    """Parse ``url``; PostgreSQL URLs without a driver get psycopg 3 (``postgresql+psycopg``).

    SQLAlchemy's default PostgreSQL driver is psycopg2, which vprloc does not install; and
    ``postgres://`` is what many hosting platforms hand out.
    """
    parsed = make_url(url)
    if parsed.drivername in ("postgres", "postgresql"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def _sqlite_on_connect(dbapi_connection: Any, _connection_record: Any) -> None:
    """Per-connection SQLite settings (see the module docstring for why each)."""
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA journal_mode=WAL")  # persistent per file; 'memory' for :memory:
    finally:
        cursor.close()


def make_engine(url: str | URL, **engine_kwargs: Any) -> Engine:
    """An engine for ``url``, set up for vprloc (extra keyword arguments go to ``create_engine``).

    SQLite: every connection gets foreign keys on, WAL and a busy timeout, and the database's
    folder is created if missing. PostgreSQL: pooled connections are checked before use
    (``pool_pre_ping``), so a database restart costs one retry, not a failed request; connecting,
    statements, locks and the wait for a pooled connection are bounded (:func:`postgres_timeouts`).
    """
    parsed = normalize_url(url)
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        database = parsed.database
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(parsed, **engine_kwargs)
        event.listen(engine, "connect", _sqlite_on_connect)
        return engine
    if backend == "postgresql":
        engine_kwargs.setdefault("pool_pre_ping", True)
        if "poolclass" not in engine_kwargs:  # the default queue pool: a bounded wait for a connection
            engine_kwargs.setdefault("pool_timeout", POOL_TIMEOUT_S)
        connect_args = {**postgres_timeouts(), **engine_kwargs.pop("connect_args", {})}
        return create_engine(parsed, connect_args=connect_args, **engine_kwargs)
    raise ValueError(
        f"unsupported database {parsed.drivername!r}: use a sqlite:/// or postgresql+psycopg:// URL"
    )


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions bound to ``engine``.

    ``expire_on_commit=False``: objects keep their loaded values after commit, so a repository
    function can commit and return the rows it wrote (e.g. to an API response) without a reload.
    """
    return sessionmaker(bind=engine, expire_on_commit=False)


def alembic_config(url: str | URL) -> Config:
    """An Alembic configuration for ``url`` that needs no ``alembic.ini``.

    The URL travels in ``config.attributes`` (not the ini's ``sqlalchemy.url``, where ``%`` in a
    password would be read as interpolation); ``migrations/env.py`` reads it from there first.
    """
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise FileNotFoundError(
            f"Alembic migrations not found at {MIGRATIONS_DIR}: run from a source checkout or an "
            "editable install (pip install -e .), which keep migrations/ next to the service package"
        )
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["url"] = normalize_url(url).render_as_string(hide_password=False)
    return config


def migrate(url: str | URL, revision: str = "head") -> None:
    """Bring the database at ``url`` to ``revision`` (default: the newest), like ``alembic upgrade``.

    Safe to call at every start and from several processes at once: the migration holds a database
    lock (SQLite's write lock, a PostgreSQL advisory lock), so the second caller waits, then finds
    the schema current and does nothing.
    """
    command.upgrade(alembic_config(url), revision)


class SchemaTooNew(Exception):
    """The database was migrated by a newer vprloc (its revision is unknown here): refuse to touch it."""


def schema_behind(url: str | URL) -> str | None:
    """Why the database is not at the newest migration (no vprloc tables, or an older revision), or None."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            current = MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()
    if current == head:
        return None
    shown = make_url(url).render_as_string(hide_password=True)
    if current is None:
        return f"the database {shown} has no vprloc tables (not migrated)"
    return f"the database {shown} is at schema revision {current}, this vprloc needs {head}"


def ensure_schema(url: str | URL) -> str | None:
    """Bring an empty or older database to head under the migration lock (see :func:`migrate`);
    returns what was done (None: already at head). A revision this code does not know (a newer
    vprloc migrated it) raises :class:`SchemaTooNew` instead of serving on a schema it cannot read."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory
    from alembic.util.exc import CommandError

    config = alembic_config(url)
    script = ScriptDirectory.from_config(config)
    head = script.get_current_head()
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            current = MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()
    if current == head:
        return None
    if current is not None:
        try:
            script.get_revision(current)
        except CommandError:
            raise SchemaTooNew(f"the database's schema is at revision {current}, which this vprloc does not know "
                               f"(its newest is {head}): run the vprloc that migrated it, or a newer one") from None
    migrate(url)
    return f"database schema migrated from {current or 'empty'} to {head}"
