"""The metadata database: SQLAlchemy 2 models, engines and Alembic migrations.

SQLite is the embedded default (one file next to the models store, nothing to run); PostgreSQL is
for production and several nodes. Typical use::

    from service.db import make_engine, migrate, resolve_database_url, session_factory

    url = resolve_database_url(data_dir="models_store")  # explicit > $VPRLOC_DATABASE_URL > SQLite
    migrate(url)                                          # Alembic upgrade head; idempotent
    Session = session_factory(make_engine(url))
    with Session() as session, session.begin():
        session.add(Map(name="campus"))
"""
from service.db.engine import (
    DATABASE_URL_ENV,
    MIGRATIONS_DIR,
    alembic_config,
    default_database_url,
    make_engine,
    migrate,
    normalize_url,
    resolve_database_url,
    session_factory,
)
from service.db.models import (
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
    UTCDateTime,
    utcnow,
)

__all__ = [
    "DATABASE_URL_ENV",
    "MIGRATIONS_DIR",
    "ApiKey",
    "Base",
    "Evaluation",
    "Job",
    "JobKind",
    "JobStatus",
    "Map",
    "MapVersion",
    "MapVersionStatus",
    "Scope",
    "UTCDateTime",
    "alembic_config",
    "default_database_url",
    "make_engine",
    "migrate",
    "normalize_url",
    "resolve_database_url",
    "session_factory",
    "utcnow",
]
