"""event producer stamp: (producer, producer_seq) of each message, stored once per session

A producer (learner, robot_sim) stamps every message it sends and sends what no recorder
acknowledged again when a recorder is back (services/common/outbox.py); the unique index makes
a copy of a message the killed recorder had committed impossible to store twice. Rows without
a stamp (older records, the study server's own messages) keep NULLs, which unique indexes let
repeat on SQLite and PostgreSQL alike.

Revision ID: 0006_event_producer
Revises: 0005_audit_log
Create Date: 2026-12-15 03:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006_event_producer"
down_revision: str | None = "0005_audit_log"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Plain ADD COLUMN (nullable, no default): no table copy on SQLite.
    op.add_column("events", sa.Column("producer", sa.String(length=160), nullable=True))
    op.add_column("events", sa.Column("producer_seq", sa.BigInteger(), nullable=True))
    op.create_index("uq_events_producer", "events", ["session_id", "producer", "producer_seq"],
                    unique=True)


def downgrade() -> None:
    op.drop_index("uq_events_producer", table_name="events")
    with op.batch_alter_table("events") as batch:
        batch.drop_column("producer_seq")
        batch.drop_column("producer")
