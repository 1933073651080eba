"""Replay results beside the sessions they came from: one row per (session, variant, seed, job)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from storage.models import Base, UTCDateTime, utcnow


class ReplayResult(Base):
    """The learning curve of one replayed experiment (``lunaa replay``, services/replay).

    ``params_key`` identifies the job's arguments (episodes, advice episodes, evaluation runs,
    base seed, self-confidence, code version), so a re-run with the same arguments finds the
    rows it already has and a run with other arguments does not mistake them for its own.
    """

    __tablename__ = "replay_results"
    __table_args__ = (
        UniqueConstraint("session_id", "variant", "seed", "params_key",
                         name="uq_replay_results_key"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    variant: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(BigInteger)
    params_key: Mapped[str] = mapped_column(String(64))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The job's arguments that ``params_key`` hashes, readable."""
    curve: Mapped[list[float]] = mapped_column(JSON)
    """Mean evaluation return after every episode."""
    mean_return: Mapped[float] = mapped_column(Float)
    """Mean of ``curve``: the per-experiment summary the statistics compare."""
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


__all__ = ["ReplayResult"]
