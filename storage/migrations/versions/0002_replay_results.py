"""replay results: learning curves of lunaa replay beside their sessions

Revision ID: 0002_replay
Revises: 0001
Create Date: 2026-12-12 09:10:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002_replay"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "replay_results",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("session_id", sa.String(length=128), nullable=False),
        sa.Column("variant", sa.String(length=64), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("params_key", sa.String(length=64), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("curve", sa.JSON(), nullable=False),
        sa.Column("mean_return", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"],
                                name=op.f("fk_replay_results_session_id_sessions")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_replay_results")),
        sa.UniqueConstraint("session_id", "variant", "seed", "params_key",
                            name="uq_replay_results_key"),
    )
    op.create_index(op.f("ix_replay_results_session_id"), "replay_results", ["session_id"])


def downgrade() -> None:
    op.drop_index(op.f("ix_replay_results_session_id"), table_name="replay_results")
    op.drop_table("replay_results")
