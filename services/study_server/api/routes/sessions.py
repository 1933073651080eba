"""Experimenter REST: study sessions, their control (published on Zenoh), events and exports."""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Iterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, Request, status
from fastapi.responses import Response, StreamingResponse

from services.common.messages import INT64_MAX
from services.study_server import sessions
from services.study_server.deps import BridgeDep, DbDep, Experimenter, RosterDep, SettingsDep
from services.study_server.errors import ApiError, ApiErrorCode
from services.study_server.schemas import (
    MAX_ID_LENGTH,
    SESSION_ID_PATTERN,
    CameraFramePublic,
    ControlRequest,
    EventPublic,
    SessionCreate,
    SessionPublic,
)
from storage import repo
from storage.models import ACTIVE_STATUSES, COMMANDS, FINAL_STATUSES, Event, StudySession

log = logging.getLogger("services.study_server")
router = APIRouter(prefix="/api/sessions", tags=["sessions"], dependencies=[Experimenter])
SessionIdPath = Annotated[str, Path(pattern=SESSION_ID_PATTERN, max_length=MAX_ID_LENGTH,
                                    description="Session id")]
Command = sessions.Command


def public(s: StudySession, request: Request, base: str | None) -> SessionPublic:
    root = (base or str(request.base_url)).rstrip("/")
    commands = [c for c, (allowed, _after) in COMMANDS.items() if s.status in allowed]
    return SessionPublic.model_validate(s).model_copy(
        update={"tablet_url": f"{root}/tablet/{s.join_code}", "commands": commands,
                "active": s.status in ACTIVE_STATUSES, "final": s.status in FINAL_STATUSES})


def _get(db: DbDep, session_id: str) -> StudySession:
    return sessions.get(db, session_id)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SessionPublic)
def create_session(body: SessionCreate, db: DbDep, request: Request,
                   settings: SettingsDep, roster: RosterDep) -> SessionPublic:
    return public(sessions.create(db, body, settings, roster), request, settings.public_url)


@router.get("", response_model=list[SessionPublic])
def list_sessions(db: DbDep, request: Request, settings: SettingsDep,
                  participant_id: Annotated[int | None, Query(ge=1, le=INT64_MAX)] = None
                  ) -> list[SessionPublic]:
    return [public(s, request, settings.public_url)
            for s in repo.list_sessions(db, participant_id=participant_id)]


@router.get("/{session_id}", response_model=SessionPublic)
def get_session(session_id: SessionIdPath, db: DbDep, request: Request,
                settings: SettingsDep) -> SessionPublic:
    return public(_get(db, session_id), request, settings.public_url)


@router.post("/{session_id}/{command}", response_model=SessionPublic)
def control(session_id: SessionIdPath, command: Command, db: DbDep, bridge: BridgeDep,
            roster: RosterDep, request: Request, settings: SettingsDep,
            body: ControlRequest | None = None) -> SessionPublic:
    """Change the session's status and publish the Control message on Zenoh
    (:func:`services.study_server.sessions.command`: exactly one of concurrent requests gets
    200, the others 409; a start takes a station and a learner, a resume hands over)."""
    s = sessions.command(db, bridge, roster, settings, session_id, command, body,
                         getattr(request.app.state, "start_resender", None))
    return public(s, request, settings.public_url)


@router.get("/{session_id}/events", response_model=list[EventPublic])
def list_events(session_id: SessionIdPath, db: DbDep,
                after_seq: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
                limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
                topic: Annotated[list[str] | None, Query(max_length=16)] = None
                ) -> list[EventPublic]:
    _get(db, session_id)
    return [EventPublic.model_validate(e) for e in
            repo.list_events(db, session_id=session_id, after_seq=after_seq, limit=limit,
                             topics=topic)]


def _rows(factory: object, session_id: str, fmt: str, with_face: bool,
          with_camera: bool = False) -> Iterator[str]:
    from services.export.tables import without_image

    topics = None if with_face else repo.topics_without_face()

    def rows(db: Any) -> Iterator[dict[str, Any]]:
        for row in repo.iter_export_rows(db, session_id=session_id, topics=topics,
                                         images=with_camera):
            if row["topic"] == "camera" and not with_camera:
                row = {**row, "payload": without_image(row["payload"])}
            yield row

    with factory() as db:  # type: ignore[operator]
        if fmt == "jsonl":
            for row in rows(db):
                yield json.dumps(row, separators=(",", ":")) + "\n"
            return
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(repo.EXPORT_COLUMNS)
        for row in rows(db):
            writer.writerow([json.dumps(row[c], separators=(",", ":")) if c == "payload"
                             else row[c] for c in repo.EXPORT_COLUMNS])
            if buf.tell() > 64 * 1024:
                yield buf.getvalue()
                buf.seek(0)
                buf.truncate()
        yield buf.getvalue()


@router.get("/{session_id}/export")
def export(session_id: SessionIdPath, db: DbDep, request: Request,
           format: Annotated[Literal["csv", "jsonl"], Query()] = "jsonl",
           with_face: bool = False, with_camera: bool = False) -> StreamingResponse:
    """Every event of the session, face data (``face_aus``) only with ``with_face=true``, the
    camera images a ``--record-camera`` server kept only with ``with_camera=true`` (else the
    frames' metadata); the file name is made from the validated session id only."""
    s = _get(db, session_id)
    media = "text/csv" if format == "csv" else "application/x-ndjson"
    return StreamingResponse(
        _rows(request.app.state.session_factory, s.id, format, with_face, with_camera),
        media_type=media,
        headers={"Content-Disposition": f'attachment; filename="lunaa-{s.id}.{format}"'})


def _frame_public(e: Event, kept: set[int]) -> CameraFramePublic:
    p = e.payload
    return CameraFramePublic(seq=e.seq, wall_ms=e.wall_ms, episode=int(p.get("episode", 0)),
                             step=int(p.get("step", 0)), motion=bool(p.get("motion", False)),
                             width=int(p.get("width", 0)), height=int(p.get("height", 0)),
                             encoding=str(p.get("encoding", "png")), stored=e.seq in kept)


@router.get("/{session_id}/frames", response_model=list[CameraFramePublic])
def list_frames(session_id: SessionIdPath, db: DbDep,
                after_seq: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
                limit: Annotated[int, Query(ge=1, le=10_000)] = 1000
                ) -> list[CameraFramePublic]:
    """The camera frames the session's participant saw, in order (images kept only with
    ``--record-camera``: ``stored``)."""
    _get(db, session_id)
    frames = repo.list_events(db, session_id=session_id, after_seq=after_seq, limit=limit,
                              topics=["camera"])
    kept = repo.kept_images(db, session_id=session_id, seqs=[e.seq for e in frames])
    return [_frame_public(e, kept) for e in frames]


@router.get("/{session_id}/frames/{seq}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}})
def get_frame(session_id: SessionIdPath, seq: Annotated[int, Path(ge=1, le=INT64_MAX)],
              db: DbDep) -> Response:
    """The image of camera event ``seq``; 404 when there is none or it was not kept."""
    _get(db, session_id)
    e = repo.get_event(db, session_id=session_id, seq=seq)
    if e is None or e.topic != "camera":
        raise ApiError(status.HTTP_404_NOT_FOUND,
                            f"event {seq} of session {session_id!r} is not a camera frame")
    image = e.image  # deferred: loaded for this one row only
    if image is None:
        raise ApiError(status.HTTP_404_NOT_FOUND,
                       f"camera frame {seq} was not kept (the server ran without "
                       "--record-camera)", ApiErrorCode.NOT_KEPT)
    media = "image/jpeg" if e.payload.get("encoding") == "jpeg" else "image/png"
    return Response(image, media_type=media, headers={"Cache-Control": "private, max-age=3600"})
