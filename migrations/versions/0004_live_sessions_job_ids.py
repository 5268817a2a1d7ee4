"""Live robot sessions in the database (every door's delete sees them); job ids never reused on SQLite.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-24

* ``live_sessions``: the sessions each running server holds, published every few seconds, so a local
  ``vprloc map delete`` (or another replica's API) refuses a version a robot streams against, exactly as
  the server's own ``DELETE`` does. Matches ``LiveSession`` in service/db/models.py.
* ``jobs`` on SQLite is rebuilt with ``AUTOINCREMENT`` (ids come from ``sqlite_sequence``, never the
  largest live id plus one), so a deleted job's id is not handed to the next job: ``/ui/jobs/1`` keeps
  meaning job 1. The sequence starts after the largest id ever used that is still visible (the largest
  row now). PostgreSQL's sequences never reuse ids: nothing changes there.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

JOB_KINDS = ("train", "evaluate")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


def _jobs(autoincrement: bool) -> sa.Table:
    """The ``jobs`` table as 0001 made it (batch mode copies it instead of reflecting the live table)."""
    ts = sa.DateTime(timezone=True)
    return sa.Table(
        "jobs", sa.MetaData(),
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False, server_default="queued"),
        sa.Column("map_version_id", sa.Integer(), nullable=True),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("stage", sa.String(200), nullable=True),
        sa.Column("progress", sa.Float(), nullable=False, server_default="0"),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("log_tail", sa.Text(), nullable=False, server_default=""),
        sa.Column("attempts", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("max_attempts", sa.Integer(), nullable=False, server_default="3"),
        sa.Column("worker_id", sa.String(200), nullable=True),
        sa.Column("heartbeat_at", ts, nullable=True),
        sa.Column("created_at", ts, nullable=False, server_default=sa.func.now()),
        sa.Column("started_at", ts, nullable=True),
        sa.Column("finished_at", ts, nullable=True),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False, server_default=sa.false()),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("timeout_seconds", sa.Integer(), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
        sa.ForeignKeyConstraint(["map_version_id"], ["map_versions.id"],
                                name=op.f("fk_jobs_map_version_id_map_versions"), ondelete="SET NULL"),
        sa.CheckConstraint(_in("kind", JOB_KINDS), name=op.f("ck_jobs_kind")),
        sa.CheckConstraint(_in("status", JOB_STATUSES), name=op.f("ck_jobs_status")),
        sa.CheckConstraint("progress >= 0 AND progress <= 1", name=op.f("ck_jobs_progress_range")),
        sa.CheckConstraint("attempts >= 0", name=op.f("ck_jobs_attempts_nonnegative")),
        sa.CheckConstraint("max_attempts >= 1", name=op.f("ck_jobs_max_attempts_positive")),
        sa.CheckConstraint("timeout_seconds IS NULL OR timeout_seconds > 0", name=op.f("ck_jobs_timeout_positive")),
        sa.Index(op.f("ix_jobs_status_created_at"), "status", "created_at"),
        sa.Index(op.f("ix_jobs_map_version_id"), "map_version_id"),
        sqlite_autoincrement=autoincrement,
    )


def _rebuild_jobs(autoincrement: bool) -> None:
    if op.get_context().dialect.name != "sqlite":
        return
    with op.batch_alter_table("jobs", copy_from=_jobs(not autoincrement), recreate="always",
                              table_kwargs={"sqlite_autoincrement": autoincrement}):
        pass


def upgrade() -> None:
    op.create_table(
        "live_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("server_id", sa.String(200), nullable=False),
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("map_name", sa.String(200), nullable=False),
        sa.Column("map_version", sa.Integer(), nullable=False),
        sa.Column("last_seen", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ttl_s", sa.Float(), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_live_sessions")),
        sa.UniqueConstraint("server_id", "robot_id", "map_name",
                            name=op.f("uq_live_sessions_server_id_robot_id_map_name")),
    )
    op.create_index(op.f("ix_live_sessions_server_id"), "live_sessions", ["server_id"])
    op.create_index(op.f("ix_live_sessions_map_name"), "live_sessions", ["map_name"])
    op.create_index(op.f("ix_live_sessions_heartbeat_at"), "live_sessions", ["heartbeat_at"])
    _rebuild_jobs(autoincrement=True)


def downgrade() -> None:
    _rebuild_jobs(autoincrement=False)
    op.drop_index(op.f("ix_live_sessions_heartbeat_at"), table_name="live_sessions")
    op.drop_index(op.f("ix_live_sessions_map_name"), table_name="live_sessions")
    op.drop_index(op.f("ix_live_sessions_server_id"), table_name="live_sessions")
    op.drop_table("live_sessions")
