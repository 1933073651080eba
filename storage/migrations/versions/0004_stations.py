"""stations: the booth a session runs at and the learner serving it; one active session per station

Revision ID: 0004_stations
Revises: 0003_participant_kind
Create Date: 2026-12-15 01:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_stations"
down_revision: str | None = "0003_participant_kind"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_ACTIVE = "station IS NOT NULL AND status IN ('running', 'paused')"


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("station", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("learner", sa.String(length=128), nullable=True))
    op.create_index("uq_sessions_station_active", "sessions", ["station"], unique=True,
                    sqlite_where=sa.text(_ACTIVE), postgresql_where=sa.text(_ACTIVE))


def downgrade() -> None:
    op.drop_index("uq_sessions_station_active", table_name="sessions")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("learner")
        batch.drop_column("station")
