"""Map versions whose training was cancelled say ``cancelled`` (not ``failed``).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24

Only the CHECK constraint on ``map_versions.status`` changes. SQLite cannot alter a constraint, so the
table is rebuilt in batch mode (rows, constraint names kept); PostgreSQL alters it in place.
Downgrading turns cancelled versions back into what older code wrote for them: ``failed`` with the
error ``cancelled``.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD_STATUSES = ("created", "training", "ready", "failed")
NEW_STATUSES = ("created", "training", "ready", "failed", "cancelled")


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


def _map_versions(statuses: Sequence[str]) -> sa.Table:
    """The ``map_versions`` table as 0001 made it, with the status check over ``statuses`` (batch mode
    copies it instead of reflecting the live table, so ``alembic upgrade --sql`` renders too)."""
    timestamp = sa.DateTime(timezone=True)
    return sa.Table(
        "map_versions", sa.MetaData(),
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("map_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False, server_default="created"),
        sa.Column("n_places", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("techniques", sa.JSON(), nullable=False),
        sa.Column("artifact_path", sa.Text(), nullable=True),
        sa.Column("manifest_sha256", sa.String(64), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", timestamp, nullable=False, server_default=sa.func.now()),
        sa.Column("ready_at", timestamp, nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_map_versions")),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name=op.f("fk_map_versions_map_id_maps"),
                                ondelete="CASCADE"),
        sa.UniqueConstraint("map_id", "version", name=op.f("uq_map_versions_map_id_version")),
        sa.CheckConstraint(_in("status", statuses), name=op.f("ck_map_versions_status")),
        sa.CheckConstraint("version >= 1", name=op.f("ck_map_versions_version_positive")),
        sa.CheckConstraint("n_places >= 0", name=op.f("ck_map_versions_n_places_nonnegative")),
    )


def _replace_status_check(old: Sequence[str], new: Sequence[str]) -> None:
    with op.batch_alter_table("map_versions", copy_from=_map_versions(old)) as batch:
        batch.drop_constraint(op.f("ck_map_versions_status"), type_="check")
        batch.create_check_constraint(op.f("ck_map_versions_status"), _in("status", new))


def upgrade() -> None:
    _replace_status_check(OLD_STATUSES, NEW_STATUSES)


def downgrade() -> None:
    op.execute("UPDATE map_versions SET status = 'failed', error = COALESCE(error, 'cancelled') "
               "WHERE status = 'cancelled'")
    _replace_status_check(NEW_STATUSES, OLD_STATUSES)
