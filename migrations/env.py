"""Alembic environment for vprloc: which database, and how a migration run is made safe.

The database URL, first found wins:

1. ``config.attributes["url"]``, set by :func:`service.db.migrate` (and so ``vprloc migrate``);
2. ``alembic -x url=...`` on the command line;
3. the ``VPRLOC_DATABASE_URL`` environment variable;
4. ``sqlalchemy.url`` in ``alembic.ini``.

Online runs hold a lock for their whole length, so that two processes starting at once (a server
and a worker) cannot both apply the same migration: the second waits, then finds nothing to do.

* PostgreSQL: one transaction (PostgreSQL has transactional DDL) holding an advisory lock.
* SQLite: one ``BEGIN IMMEDIATE`` transaction (SQLite's write lock; SQLite has transactional DDL
  too, but the Python driver would commit before each DDL statement unless told not to), with
  foreign keys off while it runs, as SQLite's and Alembic's batch mode ("move and copy") docs
  require, and ``PRAGMA foreign_key_check`` before commit so that no violation slips through.
  Batch mode (``render_as_batch``) is on: SQLite's ``ALTER TABLE`` is too limited for most changes.
"""
from __future__ import annotations

import os
import zlib
from logging.config import fileConfig

from alembic import context
from sqlalchemy import Connection, pool, text
from sqlalchemy.engine import make_url

from service.db.engine import DATABASE_URL_ENV, make_engine, normalize_url
from service.db.models import Base

config = context.config
target_metadata = Base.metadata

#: Key of the PostgreSQL advisory lock held while migrating (any fixed 64-bit number would do).
ADVISORY_LOCK_KEY = zlib.crc32(b"vprloc.migrations")

if config.config_file_name is not None:  # run by the alembic command, with alembic.ini
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def database_url() -> str:
    """The URL to migrate (see the module docstring for the order)."""
    url = (
        config.attributes.get("url")
        or context.get_x_argument(as_dictionary=True).get("url")
        or os.environ.get(DATABASE_URL_ENV)
        or config.get_main_option("sqlalchemy.url")
    )
    if not url:
        raise RuntimeError(f"no database URL: pass -x url=..., set {DATABASE_URL_ENV} or sqlalchemy.url")
    return normalize_url(url).render_as_string(hide_password=False)


def run_migrations_offline() -> None:
    """``alembic upgrade head --sql``: print the SQL instead of running it."""
    url = database_url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        render_as_batch=normalize_url(url).get_backend_name() == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


def _run_locked_sqlite(connection: Connection) -> None:
    """Run the migrations in one immediate transaction with foreign keys off (see above)."""
    # Let us issue BEGIN ourselves; the default driver mode would commit before each DDL statement.
    connection.connection.driver_connection.isolation_level = None  # type: ignore[union-attr]
    connection.exec_driver_sql("PRAGMA foreign_keys=OFF")  # a no-op inside a transaction: first
    connection.exec_driver_sql("BEGIN IMMEDIATE")
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    context.run_migrations()  # the transaction is ours, so Alembic opens none of its own
    violations = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
    if violations:
        raise RuntimeError(f"migration left foreign key violations (table, rowid, parent, fk): {violations}")
    connection.commit()


def _run_locked_postgresql(connection: Connection) -> None:
    """Run the migrations in one transaction holding an advisory lock (released at commit)."""
    with connection.begin():
        connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": ADVISORY_LOCK_KEY})
        context.configure(connection=connection, target_metadata=target_metadata)
        context.run_migrations()


def run_migrations_online() -> None:
    """Connect and migrate. A connection of its own (no pool): its settings are changed above."""
    kwargs = {}
    if make_url(database_url()).get_backend_name() == "postgresql":
        # a migration may wait for another process's migration lock and run long statements: the
        # serving connections' statement and lock timeouts are not for it
        kwargs["connect_args"] = {"options": "-c statement_timeout=0 -c lock_timeout=0"}
    engine = make_engine(database_url(), poolclass=pool.NullPool, **kwargs)
    try:
        with engine.connect() as connection:
            if engine.dialect.name == "sqlite":
                _run_locked_sqlite(connection)
            else:
                _run_locked_postgresql(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
