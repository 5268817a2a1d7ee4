"""API keys of scope ``metrics``: read ``/metrics`` and nothing else (a Prometheus scrape key).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15

Only the CHECK constraint on ``api_keys.scope`` changes. SQLite cannot alter a constraint, so the
table is rebuilt in batch mode (rows, index and constraint names kept); PostgreSQL alters it in place.
Downgrading refuses while a metrics key exists (it would violate the old constraint).
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD_SCOPES = ("robot", "operator", "admin")
NEW_SCOPES = ("metrics", "robot", "operator", "admin")


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


def _api_keys(scopes: Sequence[str]) -> sa.Table:
    """The ``api_keys`` table as 0001 made it, with the scope check over ``scopes`` (batch mode copies
    it instead of reflecting the live table, so ``alembic upgrade --sql`` renders too)."""
    timestamp = sa.DateTime(timezone=True)
    return sa.Table(
        "api_keys", sa.MetaData(),
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("prefix", sa.String(8), nullable=False),
        sa.Column("hash", sa.String(64), nullable=False),
        sa.Column("scope", sa.String(16), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("created_at", timestamp, nullable=False, server_default=sa.func.now()),
        sa.Column("revoked_at", timestamp, nullable=True),
        sa.Column("last_used_at", timestamp, nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.CheckConstraint(_in("scope", scopes), name=op.f("ck_api_keys_scope")),
        sa.Index(op.f("ix_api_keys_prefix"), "prefix", unique=True),
    )


def _replace_scope_check(old: Sequence[str], new: Sequence[str]) -> None:
    with op.batch_alter_table("api_keys", copy_from=_api_keys(old)) as batch:
        batch.drop_constraint(op.f("ck_api_keys_scope"), type_="check")
        batch.create_check_constraint(op.f("ck_api_keys_scope"), _in("scope", new))


def upgrade() -> None:
    _replace_scope_check(OLD_SCOPES, NEW_SCOPES)


def downgrade() -> None:
    op.execute("DELETE FROM api_keys WHERE scope = 'metrics'")
    _replace_scope_check(NEW_SCOPES, OLD_SCOPES)
