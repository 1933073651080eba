"""Experimenter dashboard: the page at / and the live WebSocket of one session (token needed)."""

from __future__ import annotations

import asyncio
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
from services.study_server.deps import SettingsDep, origin_ok, token_ok, ws_state
from services.study_server.schemas import SESSION_ID_PATTERN
from storage import repo

router = APIRouter(tags=["dashboard"])


@router.get("/", include_in_schema=False)
def index(settings: SettingsDep) -> FileResponse:
    return FileResponse(settings.web_dir / "index.html", media_type="text/html")


def event_frame(seq: int, topic: str, payload: dict[str, Any]) -> dict[str, Any]:
    if topic == "camera" and "data_b64" in payload:  # stored frames are shown live only
        payload = {k: v for k, v in payload.items() if k != "data_b64"}
    return {"type": "event", "seq": seq, "topic": topic, "payload": payload}


def _replay(factory: Any, session_id: str, n: int) -> tuple[list[dict[str, Any]], int] | None:
    with factory() as db:
        s = repo.get_session(db, session_id=session_id)
        if s is None:
            return None
        events = repo.latest_events(db, session_id=session_id, n=n) if n else []
        frames = [event_frame(e.seq, e.topic, e.payload) for e in events]
        last = events[-1].seq if events else 0
        status = {"type": "status", "status": s.status, "last_seq": s.last_seq}
        return [status, *frames], last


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
        replay = await run_in_threadpool(_replay, factory, session_id, settings.replay_events)
        if replay is None:
            await refuse(ws, "unknown session")
            return
        frames, last_seq = replay
        await ws.accept()
        for frame in frames:
            await ws.send_json(frame)
        sender = asyncio.create_task(pump(ws, lst, last_seq,
                                          lambda s, t, p: [event_frame(s, t, p)]))
        await read_frames(ws, lst, sender, settings.max_frame_bytes,
                          lambda _frame: lst.offer(Send({"type": "pong"})), dashboard=True)
    except WebSocketDisconnect:
        pass
    finally:
        bridge.unlisten(lst)
