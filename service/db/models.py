"""ORM models: maps and their versions, jobs, evaluations, API keys, dashboard sign-ins and the live
robot sessions servers hold.

The schema is owned by the Alembic migrations in ``migrations/versions``; these classes describe
the same tables for the ORM, and ``tests/db/test_db.py`` checks with Alembic's autogenerate compare
that the two agree on both SQLite and PostgreSQL. Change a model, write the migration, run the test.

Conventions, so the tables read the same everywhere:

* Integer surrogate primary keys named ``id``.
* Every constraint and index has an explicit name (``NAMING_CONVENTION`` below), so migrations
  can refer to them by name on every backend.
* Enumerations are stored as short strings (``VARCHAR`` + a ``CHECK`` constraint), not as
  PostgreSQL ``ENUM`` types: adding a value is then an ordinary migration on every backend.
  On the Python side they are ``str`` enums, so ``job.status == "queued"`` also holds.
* Timestamps are timezone-aware UTC datetimes (:class:`UTCDateTime`), on SQLite too.
* JSON columns hold plain JSON values. SQLAlchemy does not see in-place changes to them
  (``job.params["x"] = 1`` is *not* saved): assign a new value instead (``job.params = {...}``).
"""
from __future__ import annotations

import enum
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

#: Names for constraints and indexes that SQLAlchemy would otherwise leave to the database.
NAMING_CONVENTION: dict[str, str] = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """The current time as an aware UTC datetime (the default of every timestamp column)."""
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator[datetime]):
    """A ``TIMESTAMP WITH TIME ZONE`` that always hands back aware UTC datetimes.

    PostgreSQL keeps the offset; SQLite has no timezone type and returns naive values, which are
    the UTC wall time written here. Naive datetimes are refused on the way in: silently reading
    them as local or UTC time is how off-by-hours bugs start.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: pass an aware datetime (e.g. in UTC)")
        value = value.astimezone(timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=timezone.utc)
        return value.astimezone(timezone.utc)


class MapVersionStatus(str, enum.Enum):
    """Life cycle of a map version: ``created -> training -> ready | failed | cancelled``."""

    CREATED = "created"
    TRAINING = "training"
    READY = "ready"
    FAILED = "failed"
    CANCELLED = "cancelled"  # its training was cancelled (migration 0005)


class JobKind(str, enum.Enum):
    """What a job does."""

    TRAIN = "train"
    EVALUATE = "evaluate"


class JobStatus(str, enum.Enum):
    """Life cycle of a job: ``queued -> running -> succeeded | failed | cancelled``.

    A running job whose worker stops heart-beating may go back to ``queued`` while
    ``attempts < max_attempts``.
    """

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class Scope(str, enum.Enum):
    """API key scopes, each allowing everything the ones before it allow: metrics < robot < operator < admin.

    * ``metrics``: read ``/metrics`` only (a Prometheus scrape key: it cannot localize or read maps).
    * ``robot``: localize (open streams, query sessions).
    * ``operator``: also upload maps, run and cancel jobs and evaluations.
    * ``admin``: also manage API keys and read server-side dataset paths.
    """

    METRICS = "metrics"
    ROBOT = "robot"
    OPERATOR = "operator"
    ADMIN = "admin"


def _enum_column_type(enum_class: type[enum.Enum], length: int = 16) -> Enum:
    """A string-backed enum type that stores the members' values ("queued", not "QUEUED").

    The matching ``CHECK`` constraint is declared explicitly on each table (named, and written out
    the same way in the migration), so the type itself creates none.
    """
    return Enum(
        enum_class,
        native_enum=False,
        create_constraint=False,
        length=length,
        values_callable=lambda members: [member.value for member in members],
        validate_strings=True,
    )


def _check_in(column: str, enum_class: type[enum.Enum]) -> str:
    """SQL for ``column IN ('a', 'b', ...)`` over an enum's values (the values are our own)."""
    values = ", ".join(f"'{member.value}'" for member in enum_class)
    return f"{column} IN ({values})"


class Base(DeclarativeBase):
    """Declarative base of every vprloc table; ``Base.metadata`` is Alembic's target metadata."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON(), list[Any]: JSON()}


class Map(Base):
    """A named place: a reference traversal that robots localize against, in versions."""

    __tablename__ = "maps"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    description: Mapped[str] = mapped_column(Text, default="", server_default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())

    versions: Mapped[list[MapVersion]] = relationship(
        back_populates="map",
        order_by="MapVersion.version",
        cascade="all, delete-orphan",
        passive_deletes=True,
    )

    def __repr__(self) -> str:
        return f"Map(id={self.id!r}, name={self.name!r})"


class MapVersion(Base):
    """One uploaded reference traversal of a map and, once trained, its model artifact."""

    __tablename__ = "map_versions"
    __table_args__ = (
        UniqueConstraint("map_id", "version"),
        CheckConstraint(_check_in("status", MapVersionStatus), name="status"),
        CheckConstraint("version >= 1", name="version_positive"),
        CheckConstraint("n_places >= 0", name="n_places_nonnegative"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    map_id: Mapped[int] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"))
    #: 1, 2, 3, ... within its map.
    version: Mapped[int] = mapped_column(Integer)
    status: Mapped[MapVersionStatus] = mapped_column(
        _enum_column_type(MapVersionStatus),
        default=MapVersionStatus.CREATED,
        server_default=MapVersionStatus.CREATED.value,
    )
    #: Number of reference places (images) in the traversal.
    n_places: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: Technique names built for this version, e.g. ``["region_drosonet", "hog", "sad"]``.
    techniques: Mapped[list[Any]] = mapped_column(default=list)
    #: Path of the trained artifact, relative to the models store root; set once ready.
    artifact_path: Mapped[str | None] = mapped_column(Text)
    #: sha256 (hex) of the artifact's JSON manifest, to detect a changed or partial artifact.
    manifest_sha256: Mapped[str | None] = mapped_column(String(64))
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    ready_at: Mapped[datetime | None] = mapped_column()

    map: Mapped[Map] = relationship(back_populates="versions")

    def __repr__(self) -> str:
        return (
            f"MapVersion(id={self.id!r}, map_id={self.map_id!r}, version={self.version!r}, "
            f"status={self.status!r})"
        )


class Job(Base):
    """A training or evaluation job: a row in the DB-backed queue, updated by its worker."""

    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint(_check_in("kind", JobKind), name="kind"),
        CheckConstraint(_check_in("status", JobStatus), name="status"),
        CheckConstraint("progress >= 0 AND progress <= 1", name="progress_range"),
        CheckConstraint("attempts >= 0", name="attempts_nonnegative"),
        CheckConstraint("max_attempts >= 1", name="max_attempts_positive"),
        CheckConstraint("timeout_seconds IS NULL OR timeout_seconds > 0", name="timeout_positive"),
        # The queue's query: the oldest queued job first.
        Index("ix_jobs_status_created_at", "status", "created_at"),
        # SQLite: ids are never reused (AUTOINCREMENT, sqlite_sequence), so /ui/jobs/1 stays job 1 after
        # its deletion; PostgreSQL's sequence never reuses them anyway.
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[JobKind] = mapped_column(_enum_column_type(JobKind))
    status: Mapped[JobStatus] = mapped_column(
        _enum_column_type(JobStatus), default=JobStatus.QUEUED, server_default=JobStatus.QUEUED.value
    )
    #: The version trained or evaluated; kept as NULL when that version is deleted.
    map_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("map_versions.id", ondelete="SET NULL"), index=True
    )
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: Current stage, e.g. ``"train region_drosonet"``; free text set by the worker.
    stage: Mapped[str | None] = mapped_column(String(200))
    #: Fraction done, 0..1.
    progress: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    message: Mapped[str | None] = mapped_column(Text)
    #: The last lines of the job's log, for the dashboard.
    log_tail: Mapped[str] = mapped_column(Text, default="", server_default="")
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    max_attempts: Mapped[int] = mapped_column(Integer, default=3, server_default="3")
    worker_id: Mapped[str | None] = mapped_column(String(200))
    heartbeat_at: Mapped[datetime | None] = mapped_column()
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    started_at: Mapped[datetime | None] = mapped_column()
    finished_at: Mapped[datetime | None] = mapped_column()
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    result: Mapped[dict[str, Any] | None] = mapped_column()
    error: Mapped[str | None] = mapped_column(Text)
    #: Wall-clock limit of one attempt; NULL means no limit.
    timeout_seconds: Mapped[int | None] = mapped_column(Integer)

    map_version: Mapped[MapVersion | None] = relationship()

    def __repr__(self) -> str:
        return f"Job(id={self.id!r}, kind={self.kind!r}, status={self.status!r})"


class Evaluation(Base):
    """The stored outcome of an evaluation job: every method's metrics against one map version."""

    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    map_version_id: Mapped[int] = mapped_column(
        ForeignKey("map_versions.id", ondelete="CASCADE"), index=True
    )
    #: Method specs as given, e.g. ``["hog", "sic(hog)", "a_music(region_drosonet,hog)"]``.
    methods: Mapped[list[Any]] = mapped_column(default=list)
    #: Per-method metrics (the ``vprloc eval`` JSON layout).
    results: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())

    job: Mapped[Job] = relationship()
    map_version: Mapped[MapVersion] = relationship()

    def __repr__(self) -> str:
        return f"Evaluation(id={self.id!r}, job_id={self.job_id!r}, map_version_id={self.map_version_id!r})"


class ApiKey(Base):
    """An API key, stored as the sha256 of the key; the key itself is shown once, at creation.

    See :mod:`service.auth` for how keys are made, checked and why sha256 is the right hash here.
    """

    __tablename__ = "api_keys"
    __table_args__ = (CheckConstraint(_check_in("scope", Scope), name="scope"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    #: The first 8 characters of the key's random part: shown in listings and used for lookup.
    prefix: Mapped[str] = mapped_column(String(8), unique=True, index=True)
    #: sha256 of the whole key, lowercase hex.
    hash: Mapped[str] = mapped_column(String(64))
    scope: Mapped[Scope] = mapped_column(_enum_column_type(Scope))
    #: Who or what holds the key, e.g. ``"robot-17"`` or ``"alice"``.
    name: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    revoked_at: Mapped[datetime | None] = mapped_column()
    last_used_at: Mapped[datetime | None] = mapped_column()

    def __repr__(self) -> str:
        return f"ApiKey(id={self.id!r}, prefix={self.prefix!r}, scope={self.scope!r}, name={self.name!r})"


class WebSignIn(Base):
    """A dashboard sign-in: the browser's session cookie, stored so that any replica serves it and a
    restart signs no one out (see :mod:`service.web.auth`).

    Only ``sha256(token)`` is stored, and the API key the browser signed in with is kept *sealed
    with the token* (a one-time pad drawn from HMAC-SHA256 keyed by the token): the database alone
    yields neither a cookie nor a key. The row goes with its key (``ON DELETE CASCADE``).
    """

    __tablename__ = "web_signins"

    id: Mapped[int] = mapped_column(primary_key=True)
    #: sha256 of the cookie's token, lowercase hex.
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    api_key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), index=True)
    #: the API key XOR the token's pad, hex.
    sealed_key: Mapped[str] = mapped_column(String(256))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    expires_at: Mapped[datetime] = mapped_column(index=True)

    def __repr__(self) -> str:
        return f"WebSignIn(id={self.id!r}, api_key_id={self.api_key_id!r}, expires_at={self.expires_at!r})"


class LiveSession(Base):
    """A robot session a running server holds (streaming, or idle within ``session_ttl_s``), published
    by that server every few seconds so that a delete through any door — the local ``vprloc map
    delete``, another replica's API — sees it and refuses the version (:mod:`service.db.live`).

    A server replaces its rows on every publish (``heartbeat_at``) and deletes them when it stops;
    rows of a server that died stop counting once their heartbeat is older than the freshness window.
    """

    __tablename__ = "live_sessions"
    __table_args__ = (UniqueConstraint("server_id", "robot_id", "map_name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    #: the publishing server: host, pid and a random part, unique per process
    server_id: Mapped[str] = mapped_column(String(200), index=True)
    robot_id: Mapped[str] = mapped_column(String(128))
    map_name: Mapped[str] = mapped_column(String(200), index=True)
    map_version: Mapped[int] = mapped_column(Integer)
    #: the session's last frame
    last_seen: Mapped[datetime] = mapped_column()
    #: the server's session TTL: an idle session ends this long after its last frame
    ttl_s: Mapped[float] = mapped_column(Float)
    #: when the server last published it: the row counts while this is fresh
    heartbeat_at: Mapped[datetime] = mapped_column(index=True)

    def __repr__(self) -> str:
        return (f"LiveSession(server_id={self.server_id!r}, robot_id={self.robot_id!r}, map_name={self.map_name!r}, "
                f"map_version={self.map_version!r})")
