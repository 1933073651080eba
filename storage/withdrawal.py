"""Withdrawing a participant: everything recorded of them goes in one transaction, sessions
(:mod:`storage.repo`'s tables) and study visits (:mod:`storage.visits`') alike; an audit row
says when, by whom and how much went."""

from __future__ import annotations

from typing import Any, cast

from sqlalchemy import delete, text
from sqlalchemy.engine import CursorResult, Result
from sqlalchemy.orm import Session

from storage.models import (
    ACTIVE_STATUSES,
    AuditEntry,
    Event,
    Participant,
    ReplayResult,
    StudySession,
)
from storage.repo import get_participant
from storage.visits import delete_visit_records


class ParticipantBusy(ValueError):
    """The participant has a running or paused session: stop it before deleting."""


def _rowcount(result: Result[Any]) -> int:
    return cast(CursorResult[Any], result).rowcount


def delete_participant(db: Session, *, participant_id: int, actor: str) -> dict[str, int] | None:
    """Withdraw a participant: delete their sessions with every event (camera frames and face
    data included) and replay result, their questionnaire answers and consents, then the
    participant, and leave an audit row saying when, by whom and how much went (never what).
    Their study visits stay as shells without them (status ``withdrawn``, slot freed with an
    ``assignments`` row: storage.visits.delete_visit_records). One transaction. None if
    there is no such participant; :class:`ParticipantBusy` while one of their sessions runs
    or is paused."""
    sqlite = db.get_bind().dialect.name == "sqlite"
    if sqlite:  # overwrite the freed pages, so the data is gone from the file, not just unlinked
        db.execute(text("PRAGMA secure_delete = ON"))
    participant = get_participant(db, participant_id=participant_id)
    if participant is None:
        return None
    ids = [s.id for s in participant.sessions]
    busy = [s.id for s in participant.sessions if s.status in ACTIVE_STATUSES]
    if busy:
        raise ParticipantBusy(f"participant {participant_id} has session(s) {', '.join(busy)} "
                              "running or paused: stop them first")
    counts = {"participant_id": participant_id, "sessions": len(ids), "events": 0,
              "replay_results": 0}
    counts.update(delete_visit_records(db, participant_id=participant_id, actor=actor))
    if ids:
        counts["events"] = _rowcount(db.execute(delete(Event).where(Event.session_id.in_(ids))))
        counts["replay_results"] = _rowcount(db.execute(
            delete(ReplayResult).where(ReplayResult.session_id.in_(ids))))
        db.execute(delete(StudySession).where(StudySession.id.in_(ids)))
    db.execute(delete(Participant).where(Participant.id == participant_id))
    db.add(AuditEntry(actor=actor[:128], action="participant_deleted", detail=counts))
    db.commit()
    db.expire_all()
    if sqlite:  # the WAL still holds the old pages until a checkpoint resets it
        db.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
        db.commit()
    return counts


__all__ = ["ParticipantBusy", "delete_participant"]
