"""participant kind: real people and lunaa simulate's simulated participants told apart

Revision ID: 0003_participant_kind
Revises: 0002_replay
Create Date: 2026-12-15 00:50:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003_participant_kind"
down_revision: str | None = "0002_replay"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Participants recorded before this migration are taken as real: the offline jobs then keep
    # using them as before (a database of `lunaa simulate` runs from before can be relabelled
    # with UPDATE participants SET kind = 'simulated' WHERE code LIKE 'sim-%').
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("kind", sa.String(length=16), nullable=False,
                                   server_default="real"))
        batch.create_check_constraint(op.f("ck_participants_kind"), "kind IN ('real', 'simulated')")


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(op.f("ck_participants_kind"), type_="check")
        batch.drop_column("kind")
