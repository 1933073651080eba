"""Experimenter dashboard: the page at / and the live WebSocket of one session (token needed)."""

from __future__ import annotations

import asyncio
import logging
import re
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from services.study_server.api.routes._ws import (
    pump,
    read_frames,
    refuse,
)
from services.study_server.bridge import Send
from services.study_server.dashboard_view import DashboardView
from services.study_server.deps import SettingsDep, origin_ok, token_ok, ws_state
from services.study_server.schemas import SESSION_ID_PATTERN
from storage import repo

log = logging.getLogger("services.study_server")
router = APIRouter(tags=["dashboard"])


@router.get("/", include_in_schema=False)
def index(settings: SettingsDep) -> FileResponse:
    return FileResponse(settings.web_dir / "index.html", media_type="text/html")


def _replay(factory: Any, session_id: str, n: int,
            protocol_dir: Any) -> tuple[list[dict[str, Any]], int, DashboardView] | None:
    from services.protocols import load_protocol

    with factory() as db:
        s = repo.get_session(db, session_id=session_id)
        if s is None:
            return None
        try:
            view = DashboardView(load_protocol(s.protocol, protocol_dir))
        except Exception:  # noqa: BLE001 - a protocol file gone since: the events still show
            log.exception("protocol %r of session %s", s.protocol, s.id)
            view = DashboardView(None)
        # Camera frames (several per action) would crowd the decisions out of the window, and
        # the page shows only live ones.
        events = repo.latest_events(db, session_id=session_id, n=n,
                                    skip_topics=("camera",)) if n else []
        frames = [f for e in events for f in view.frames(e.seq, e.topic, e.payload)
                  if f["type"] == "event"]  # the replay ends in the row's status, sent first
        view.set_status(s.status)
        last = events[-1].seq if events else 0
        status = {"type": "status", "status": s.status, "last_seq": s.last_seq}
        hello = view.hello(session_id=s.id, status=s.status, last_seq=s.last_seq)
        return [status, hello, *frames], last, view


@router.websocket("/ws/sessions/{session_id}")
async def session_socket(ws: WebSocket, session_id: str) -> None:
    """Live committed events of one session, after a replay of the latest ones."""
    settings, factory, bridge = ws_state(ws)
    if not origin_ok(ws, settings):
        await refuse(ws, "origin not allowed")
        return
    if not token_ok(settings, ws.query_params.get("token")):
        await refuse(ws, "missing or wrong experimenter token")
        return
    if not re.match(SESSION_ID_PATTERN, session_id):
        await refuse(ws, "malformed session id")
        return
    lst = bridge.listen(session_id)
    try:
        replay = await run_in_threadpool(_replay, factory, session_id, settings.replay_events,
                                         settings.protocol_dir)
        if replay is None:
            await refuse(ws, "unknown session")
            return
        frames, last_seq, view = replay
        await ws.accept()
        for frame in frames:
            await ws.send_json(frame)
        picture = bridge.latest_camera(session_id)  # a new tab sees the scene at once
        if picture is not None:
            await ws.send_json(picture)
        sender = asyncio.create_task(pump(ws, lst, last_seq, view.frames, view.set_status))
        await read_frames(ws, lst, sender, settings.max_frame_bytes,
                          lambda _frame: lst.offer(Send({"type": "pong"})), dashboard=True)
    except WebSocketDisconnect:
        pass
    finally:
        bridge.unlisten(lst)
