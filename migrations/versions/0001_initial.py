"""Initial schema: maps, map versions, jobs, evaluations, API keys.

Revision ID: 0001
Revises:
Create Date: 2025-12-13

Written by hand to match service/db/models.py; tests/test_db.py checks that they agree.
Enumerations are VARCHAR + named CHECK constraints (no PostgreSQL ENUM types), timestamps are
TIMESTAMP WITH TIME ZONE in UTC. Every name is wrapped in ``op.f()``: it is final, and the models'
naming convention (which Alembic applies to migrations too) must not rewrite it.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

MAP_VERSION_STATUSES = ("created", "training", "ready", "failed")
JOB_KINDS = ("train", "evaluate")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
SCOPES = ("robot", "operator", "admin")


def _in(column: str, values: Sequence[str]) -> str:
    """SQL for ``column IN ('a', 'b', ...)``."""
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


def _timestamp(name: str, *, nullable: bool = True) -> sa.Column:
    """A UTC timestamp column; ``created_at`` style columns (not nullable) default to now()."""
    if nullable:
        return sa.Column(name, sa.DateTime(timezone=True), nullable=True)
    return sa.Column(name, sa.DateTime(timezone=True), nullable=False, server_default=sa.func.now())


def upgrade() -> None:
    op.create_table(
        "maps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("description", sa.Text(), nullable=False, server_default=""),
        _timestamp("created_at", nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_maps")),
        sa.UniqueConstraint("name", name=op.f("uq_maps_name")),
    )

    op.create_table(
        "map_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("map_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False, server_default="created"),
        sa.Column("n_places", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("techniques", sa.JSON(), nullable=False),
        sa.Column("artifact_path", sa.Text(), nullable=True),
        sa.Column("manifest_sha256", sa.String(64), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        _timestamp("created_at", nullable=False),
        _timestamp("ready_at"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_map_versions")),
        sa.ForeignKeyConstraint(
            ["map_id"], ["maps.id"], name=op.f("fk_map_versions_map_id_maps"), ondelete="CASCADE"
        ),
        sa.UniqueConstraint("map_id", "version", name=op.f("uq_map_versions_map_id_version")),
        sa.CheckConstraint(_in("status", MAP_VERSION_STATUSES), name=op.f("ck_map_versions_status")),
        sa.CheckConstraint("version >= 1", name=op.f("ck_map_versions_version_positive")),
        sa.CheckConstraint("n_places >= 0", name=op.f("ck_map_versions_n_places_nonnegative")),
    )

    op.create_table(
        "jobs",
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
        _timestamp("heartbeat_at"),
        _timestamp("created_at", nullable=False),
        _timestamp("started_at"),
        _timestamp("finished_at"),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False, server_default=sa.false()),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("timeout_seconds", sa.Integer(), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
        sa.ForeignKeyConstraint(
            ["map_version_id"],
            ["map_versions.id"],
            name=op.f("fk_jobs_map_version_id_map_versions"),
            ondelete="SET NULL",
        ),
        sa.CheckConstraint(_in("kind", JOB_KINDS), name=op.f("ck_jobs_kind")),
        sa.CheckConstraint(_in("status", JOB_STATUSES), name=op.f("ck_jobs_status")),
        sa.CheckConstraint("progress >= 0 AND progress <= 1", name=op.f("ck_jobs_progress_range")),
        sa.CheckConstraint("attempts >= 0", name=op.f("ck_jobs_attempts_nonnegative")),
        sa.CheckConstraint("max_attempts >= 1", name=op.f("ck_jobs_max_attempts_positive")),
        sa.CheckConstraint(
            "timeout_seconds IS NULL OR timeout_seconds > 0", name=op.f("ck_jobs_timeout_positive")
        ),
    )
    # The queue's query: the oldest queued job first.
    op.create_index(op.f("ix_jobs_status_created_at"), "jobs", ["status", "created_at"])
    op.create_index(op.f("ix_jobs_map_version_id"), "jobs", ["map_version_id"])

    op.create_table(
        "evaluations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("map_version_id", sa.Integer(), nullable=False),
        sa.Column("methods", sa.JSON(), nullable=False),
        sa.Column("results", sa.JSON(), nullable=False),
        _timestamp("created_at", nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluations")),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_evaluations_job_id_jobs"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["map_version_id"],
            ["map_versions.id"],
            name=op.f("fk_evaluations_map_version_id_map_versions"),
            ondelete="CASCADE",
        ),
    )
    op.create_index(op.f("ix_evaluations_job_id"), "evaluations", ["job_id"])
    op.create_index(op.f("ix_evaluations_map_version_id"), "evaluations", ["map_version_id"])

    op.create_table(
        "api_keys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("prefix", sa.String(8), nullable=False),
        sa.Column("hash", sa.String(64), nullable=False),
        sa.Column("scope", sa.String(16), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        _timestamp("created_at", nullable=False),
        _timestamp("revoked_at"),
        _timestamp("last_used_at"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.CheckConstraint(_in("scope", SCOPES), name=op.f("ck_api_keys_scope")),
    )
    # Keys are looked up by prefix; unique, so a lookup finds at most one key.
    op.create_index(op.f("ix_api_keys_prefix"), "api_keys", ["prefix"], unique=True)


def downgrade() -> None:
    op.drop_index(op.f("ix_api_keys_prefix"), table_name="api_keys")
    op.drop_table("api_keys")
    op.drop_index(op.f("ix_evaluations_map_version_id"), table_name="evaluations")
    op.drop_index(op.f("ix_evaluations_job_id"), table_name="evaluations")
    op.drop_table("evaluations")
    op.drop_index(op.f("ix_jobs_map_version_id"), table_name="jobs")
    op.drop_index(op.f("ix_jobs_status_created_at"), table_name="jobs")
    op.drop_table("jobs")
    op.drop_table("map_versions")
    op.drop_table("maps")
