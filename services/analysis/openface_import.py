"""Attach an OpenFace 2.0 recording to a recorded session as ``face_aus`` events, by timestamps.

A frame's capture time (epoch ms) is ``start_wall_ms + 1000 * timestamp``: OpenFace's
``timestamp`` is seconds from the start of the video, ``start_wall_ms`` the wall clock at which
the video started. It is given directly (``start_wall_ms``) or as ``offset_ms`` after the
session's start (its first recorded event); by default the video started with the session.
Frames whose capture time falls outside the session's span (first to last recorded event,
not counting face frames) are refused and counted. Each stored event's ``wall_ms`` is the
frame's capture time; ``payload.source`` names the CSV file.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common.keys import Topic
from services.common.messages import FaceAUs

BATCH = 5000


@dataclass
class ImportResult:
    session_id: str
    start_wall_ms: float
    span_ms: tuple[float, float]
    stored: int = 0
    outside: int = 0
    malformed: int = 0
    malformed_reasons: dict[str, int] = field(default_factory=dict)


def session_span(db: Any, session_id: str) -> tuple[float, float, bool]:
    """(first, last) wall_ms of the session's non-face events, and whether it has face events."""
    from sqlalchemy import func, select

    from storage.models import Event

    row = db.execute(select(func.min(Event.wall_ms), func.max(Event.wall_ms))
                     .where(Event.session_id == session_id,
                            Event.topic != Topic.FACE_AUS.value)).one()
    n_face = db.scalar(select(func.count()).select_from(Event).where(
        Event.session_id == session_id, Event.topic == Topic.FACE_AUS.value))
    if row[0] is None:
        raise ValueError(f"session {session_id!r} has no recorded events to align to")
    return float(row[0]), float(row[1]), bool(n_face)


def import_openface(factory: Any, *, session_id: str, csv_path: str,
                    offset_ms: float | None = None, start_wall_ms: float | None = None,
                    force: bool = False) -> ImportResult:
    """Read ``csv_path`` and append its frames inside the session's span as ``face_aus``."""
    from services.cue_fusion.openface import ParseStats, read_openface_csv
    from storage import repo

    if offset_ms is not None and start_wall_ms is not None:
        raise ValueError("give --offset-ms or --start-wall-ms, not both")
    path = Path(csv_path)
    if not path.is_file():
        raise ValueError(f"--csv {csv_path}: no such file")
    with factory() as db:
        if repo.get_session(db, session_id=session_id) is None:
            raise ValueError(f"--session {session_id}: no such session in the database")
        first, last, has_face = session_span(db, session_id)
    if has_face and not force:
        raise ValueError(f"session {session_id} already has face_aus events; importing more "
                         "would mix two face streams (use --force to add them anyway)")
    stats = ParseStats()
    frames = read_openface_csv(path, stats)
    start = start_wall_ms if start_wall_ms is not None else first + (offset_ms or 0.0)
    res = ImportResult(session_id, start, (first, last), malformed=stats.malformed_total,
                       malformed_reasons=dict(stats.malformed))
    events = []
    for fr in frames:
        capture = start + 1000.0 * fr.timestamp
        if not first <= capture <= last:
            res.outside += 1
            continue
        msg = FaceAUs(session_id=session_id, frame=fr.frame, capture_ms=capture,
                      confidence=fr.confidence, success=fr.success, timestamp_ms=capture,
                      intensities={k[:4]: v for k, v in fr.aus.items()})
        # The message alone: the CSV's file name (often the participant's) is not stored.
        payload = msg.model_dump(mode="json", by_alias=True)
        events.append((Topic.FACE_AUS.value, payload, time.monotonic_ns(), capture))
    with factory() as db:
        for i in range(0, len(events), BATCH):
            repo.append_events(db, session_id=session_id, events=events[i:i + BATCH])
    res.stored = len(events)
    return res
