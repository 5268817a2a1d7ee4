"""Dashboard sign-ins in the database: any replica serves any operator, a restart signs no one out.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

Written by hand to match ``WebSignIn`` in service/db/models.py (tests/test_db.py checks they agree);
names wrapped in ``op.f()`` as in 0001.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "web_signins",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(64), nullable=False),
        sa.Column("api_key_id", sa.Integer(), nullable=False),
        sa.Column("sealed_key", sa.String(256), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=sa.func.now()),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_web_signins")),
        sa.ForeignKeyConstraint(["api_key_id"], ["api_keys.id"], name=op.f("fk_web_signins_api_key_id_api_keys"),
                                ondelete="CASCADE"),
    )
    op.create_index(op.f("ix_web_signins_token_hash"), "web_signins", ["token_hash"], unique=True)
    op.create_index(op.f("ix_web_signins_api_key_id"), "web_signins", ["api_key_id"])
    op.create_index(op.f("ix_web_signins_expires_at"), "web_signins", ["expires_at"])


def downgrade() -> None:
    op.drop_index(op.f("ix_web_signins_expires_at"), table_name="web_signins")
    op.drop_index(op.f("ix_web_signins_api_key_id"), table_name="web_signins")
    op.drop_index(op.f("ix_web_signins_token_hash"), table_name="web_signins")
    op.drop_table("web_signins")
