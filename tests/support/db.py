"""Database fixtures for running a suite against both SQLite and PostgreSQL.

Load them for the whole suite with ``pytest_plugins = ["tests.support.db"]`` in
``tests/conftest.py`` (or import the fixtures you use into a test module).

* ``sqlite_url``: a SQLite file in the test's ``tmp_path`` (empty, not migrated).
* ``postgres_url``: a throwaway PostgreSQL database ``<VPRLOC_TEST_PREFIX>_<random>`` (default prefix
  ``vprloc_test``, see tests/support/isolation.py), created for the test and dropped after it, so
  parallel runs never share state. Skipped, saying why, when PostgreSQL is
  unreachable; set ``VPRLOC_REQUIRE_POSTGRES=1`` to make that a failure instead (e.g. in CI).
* ``module_postgres_url``: the same, made once for a test module and dropped after its last test.
* ``database_url``: parametrised over both (test ids ``[sqlite]`` and ``[postgresql]``).
* ``migrated_database_url``: ``database_url`` brought to the newest migration.
* ``db_sessions``: a session factory on ``migrated_database_url`` (engine disposed afterwards).

Which PostgreSQL: ``VPRLOC_TEST_POSTGRES_URL`` (a URL of any database the user may connect to
and that user needs CREATEDB), else ``127.0.0.1:5432`` database ``test`` as user ``postgres``
then ``root`` (trust auth), the first that connects.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path

import pytest
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

from service.db import make_engine, migrate, normalize_url, session_factory
from tests.support.isolation import database_name

POSTGRES_URL_ENV = "VPRLOC_TEST_POSTGRES_URL"
REQUIRE_POSTGRES_ENV = "VPRLOC_REQUIRE_POSTGRES"
_DEFAULT_ADMIN_URLS = (
    "postgresql+psycopg://postgres@127.0.0.1:5432/test",
    "postgresql+psycopg://root@127.0.0.1:5432/test",
)


@functools.lru_cache(maxsize=1)
def _postgres_admin_url() -> tuple[str | None, str]:
    """``(url, "")`` of a PostgreSQL that answers, or ``(None, why not)``; tried once per run."""
    explicit = os.environ.get(POSTGRES_URL_ENV)
    candidates = (explicit,) if explicit else _DEFAULT_ADMIN_URLS
    errors = []
    for candidate in candidates:
        url = normalize_url(candidate)
        engine = create_engine(url, poolclass=NullPool, connect_args={"connect_timeout": 3})
        try:
            with engine.connect() as connection:
                connection.exec_driver_sql("SELECT 1")
            return url.render_as_string(hide_password=False), ""
        except SQLAlchemyError as error:
            first_line = str(error.orig if hasattr(error, "orig") else error).strip().splitlines()[0]
            errors.append(f"{url.render_as_string(hide_password=True)}: {first_line}")
        finally:
            engine.dispose()
    tried = "; ".join(errors)
    return None, f"PostgreSQL unreachable ({tried}); set {POSTGRES_URL_ENV} to point elsewhere"


def _admin_url_or_skip() -> str:
    url, reason = _postgres_admin_url()
    if url is None:
        if os.environ.get(REQUIRE_POSTGRES_ENV) == "1":
            pytest.fail(f"{reason} and {REQUIRE_POSTGRES_ENV}=1")
        pytest.skip(reason)
    return url


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    """URL of an empty SQLite database file in ``tmp_path``."""
    return f"sqlite:///{tmp_path / 'vprloc.sqlite'}"


@contextmanager
def throwaway_postgres() -> Iterator[str]:
    """URL of a new, empty PostgreSQL database, dropped on leaving (open connections too); skips (or
    fails, with ``VPRLOC_REQUIRE_POSTGRES=1``) when PostgreSQL is unreachable."""
    admin_url = _admin_url_or_skip()
    name = database_name()
    admin = create_engine(admin_url, poolclass=NullPool, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.exec_driver_sql(f'CREATE DATABASE "{name}"')
        try:
            yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
        finally:
            with admin.connect() as connection:
                # FORCE (PostgreSQL 13+) ends sessions a test left open, e.g. an undisposed engine.
                connection.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    finally:
        admin.dispose()


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """URL of a new, empty PostgreSQL database, dropped after the test (open connections too)."""
    with throwaway_postgres() as url:
        yield url


def backend_url(backend: str, folder: Path) -> AbstractContextManager[str]:
    """An empty database of ``backend`` ("sqlite": a file in ``folder``; "postgresql": see
    :func:`throwaway_postgres`), for a fixture parametrised over both wider than one test."""
    if backend == "sqlite":
        return nullcontext(f"sqlite:///{folder / 'vprloc.sqlite'}")
    return throwaway_postgres()


@pytest.fixture(scope="module")
def module_postgres_url() -> Iterator[str]:
    """As ``postgres_url``, shared by one module's tests (e.g. servers started once per module)."""
    with throwaway_postgres() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest) -> str:
    """An empty database on each backend in turn (PostgreSQL skipped when unreachable)."""
    fixture = "sqlite_url" if request.param == "sqlite" else "postgres_url"
    return request.getfixturevalue(fixture)


@pytest.fixture
def migrated_database_url(database_url: str) -> str:
    """``database_url`` with every migration applied."""
    migrate(database_url)
    return database_url


@pytest.fixture
def db_sessions(migrated_database_url: str) -> Iterator[sessionmaker[Session]]:
    """Sessions on a migrated database of each backend, from :func:`service.db.session_factory`."""
    engine = make_engine(migrated_database_url)
    try:
        yield session_factory(engine)
    finally:
        engine.dispose()
