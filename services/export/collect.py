"""The session tables of a study database: its sessions' recorded events and replay results
read through :mod:`storage` and flattened by :mod:`services.export.tables` (used by ``lunaa
export`` and by its study data package)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from services.export.tables import COLUMNS, event_rows, replay_rows


def _replay_results(db: Any, session_ids: list[str]) -> list[Any]:
    from sqlalchemy import inspect, select

    from storage.models import ReplayResult

    if not inspect(db.get_bind()).has_table(ReplayResult.__tablename__):
        return []  # a database from before the replay migration
    query = (select(ReplayResult).where(ReplayResult.session_id.in_(session_ids))
             .order_by(ReplayResult.session_id, ReplayResult.variant, ReplayResult.seed))
    return list(db.scalars(query))


def collect_tables(db: Any, sessions: list[Any], *, with_face: bool,
                   put_image: Callable[[int, Any], str | None] | None = None,
                   ) -> tuple[dict[str, list[dict[str, Any]]], dict[str, set[str]]]:
    """Rows of every session table (:data:`COLUMNS`) for ``sessions`` (storage models), and
    the participant codes used per kind; face data only ``with_face``; camera images only
    with ``put_image(seq, payload)``, which writes one as a file and gives its path (never
    into a cell)."""
    from storage import repo

    tables: dict[str, list[dict[str, Any]]] = {t: [] for t in COLUMNS}
    used: dict[str, set[str]] = {}
    for s in sessions:
        used.setdefault(s.participant.kind, set()).add(s.participant.code)
        topics = None if with_face else repo.topics_without_face()
        rows = event_rows(s.id, repo.iter_export_rows(db, session_id=s.id, topics=topics,
                                                      images=put_image is not None),
                          put_image)
        for name, values in rows.items():
            tables[name] += values
        tables["sessions"].append({
            "session_id": s.id, "participant_code": s.participant.code,
            "participant_kind": s.participant.kind,
            "protocol": s.protocol, "variant": s.variant, "seed": s.seed,
            "status": s.status,
            "started_at": s.started_at.isoformat() if s.started_at else None,
            "ended_at": s.ended_at.isoformat() if s.ended_at else None,
            "n_events": len(rows["events"])})
    for result in _replay_results(db, [s.id for s in sessions]):
        for name, values in replay_rows(result).items():
            tables[name] += values
    return tables, used
