"""Experimenter dashboard: the page at / and the live WebSocket of one session (token needed).

The socket authenticates in its first frame, ``{"type": "auth", "token": "..."}``, never in
its URL: a URL lands in access logs, proxies' logs and the browser's history. A socket whose
first frame is not that within :data:`AUTH_TIMEOUT_S`, or carries a wrong token, is closed
with 1008 (policy) and gets nothing else; a URL with ``?token=`` is refused outright, so no
client keeps putting the token there.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from services.common.keys import is_play, is_valid_session_id
from services.study_server.api.routes._ws import (
    POLICY,
    pump,
    read_frames,
    refuse,
)
from services.study_server.bridge import Send
from services.study_server.dashboard_view import DashboardView
from services.study_server.deps import SettingsDep, client_address, origin_ok, token_ok, ws_state
from storage import repo

log = logging.getLogger("services.study_server")
router = APIRouter(tags=["dashboard"])
#: How long an accepted dashboard socket may take to send its auth frame.
AUTH_TIMEOUT_S = 10.0
#: Largest auth frame read (a token is far shorter).
AUTH_FRAME_BYTES = 4096


@router.get("/", include_in_schema=False)
def index(settings: SettingsDep) -> FileResponse:
    return FileResponse(settings.web_dir / "dashboard" / "index.html", media_type="text/html")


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
        for e in repo.list_events(db, session_id=session_id, topics=("advice",)):
            view.add_advice(e.payload)  # the timing card covers every advice, not the latest
        # Camera frames (several per action) would crowd the decisions out of the window, and
        # the page shows only live ones.
        events = repo.latest_events(db, session_id=session_id, n=n,
                                    skip_topics=("camera",)) if n else []
        frames = [f for e in events for f in view.frames(e.seq, e.topic, e.payload)
                  if f["type"] == "event"]  # the replay ends in the row's status, sent first
        # Read after the events: a control committed meanwhile (a start while this tab
        # connects) is in the replay, so its status must be too; the row changes before its
        # control is published. (It was read before them: the page kept "created".)
        db.refresh(s)
        view.set_status(s.status)
        last = events[-1].seq if events else 0
        status = {"type": "status", "status": s.status, "last_seq": s.last_seq}
        holds = [e.payload for e in repo.list_events(db, session_id=session_id,
                                                     topics=("hold",))]
        hello = view.hello(session_id=s.id, status=s.status, last_seq=s.last_seq, holds=holds)
        return [status, hello, *frames, view.timing()], last, view


def _play_replay(plays: Any, session_id: str, protocol_dir: Any
                 ) -> tuple[list[dict[str, Any]], int, DashboardView] | None:
    """What a socket watching a running play gets first (as :func:`_replay` for a recorded
    session): its status, its names and plan (the recorded session's protocol), which play
    it is and that it is read-only, and its latest messages; None when no such play runs."""
    from services.protocols import load_protocol

    found = None if plays is None else plays.get(session_id)
    if found is None:
        return None
    play, recent = found
    try:
        view = DashboardView(load_protocol(play.protocol, protocol_dir), status="running")
    except Exception:  # noqa: BLE001 - a protocol this server does not have: events still show
        view = DashboardView(None, status="running")
    frames = [f for seq, topic, payload in recent if topic != "camera"
              for f in view.frames(seq, topic, payload) if f["type"] == "event"]
    hello = {**view.hello(session_id=session_id, status="running", last_seq=play.seq),
             "play": play.public(), "read_only": True}
    last = recent[-1][0] if recent else 0
    return [{"type": "status", "status": "running", "last_seq": play.seq}, hello, *frames], \
        last, view


async def _auth_token(ws: WebSocket) -> str | None:
    """The token of the socket's first frame ``{"type": "auth", "token": ...}``; None when
    the frame is late, not that, or the client left."""
    try:
        msg = await asyncio.wait_for(ws.receive(), AUTH_TIMEOUT_S)
    except TimeoutError:
        return None
    text = msg.get("text") if msg.get("type") == "websocket.receive" else None
    if not isinstance(text, str) or len(text) > AUTH_FRAME_BYTES:
        return None
    try:
        frame = json.loads(text)
    except ValueError:
        return None
    if not isinstance(frame, dict) or frame.get("type") != "auth":
        return None
    token = frame.get("token")
    return token if isinstance(token, str) else None


@router.websocket("/ws/sessions/{session_id}")
async def session_socket(ws: WebSocket, session_id: str) -> None:
    """Live committed events of one session, after a replay of the latest ones."""
    settings, factory, bridge = ws_state(ws)
    if not origin_ok(ws, settings):
        await refuse(ws, "origin not allowed")
        return
    if "token" in ws.query_params:
        await refuse(ws, "the token goes in the first frame, not in the URL")
        return
    if not is_valid_session_id(session_id):
        await refuse(ws, "malformed session id")
        return
    limiter, addr = ws.app.state.token_limiter, client_address(ws)
    if limiter.retry_after(addr) is not None:  # too many wrong tokens from there: wait
        await refuse(ws, "too many failed tokens")
        return
    await ws.accept()
    if not token_ok(settings, await _auth_token(ws)):
        limiter.fail(addr)
        await ws.close(code=POLICY, reason="missing or wrong experimenter token")
        return
    lst = bridge.listen(session_id)
    try:
        if is_play(session_id):  # lunaa play's replay: watched, never recorded
            replay = await run_in_threadpool(_play_replay, getattr(ws.app.state, "plays", None),
                                             session_id, settings.protocol_dir)
        else:
            replay = await run_in_threadpool(_replay, factory, session_id,
                                             settings.replay_events, settings.protocol_dir)
        if replay is None:
            await ws.close(code=POLICY, reason="unknown session" if not is_play(session_id)
                           else "no such play running")
            return
        frames, last_seq, view = replay
        for frame in frames:
            await ws.send_json(frame)
        picture = bridge.latest_camera(session_id)  # a new tab sees the scene at once
        if picture is not None:
            await ws.send_bytes(picture.data)
        sender = asyncio.create_task(pump(ws, lst, last_seq, view.frames, view.set_status))
        await read_frames(ws, lst, sender, settings.max_frame_bytes,
                          lambda _frame: lst.offer(Send({"type": "pong"})), dashboard=True)
    except WebSocketDisconnect:
        pass
    finally:
        bridge.unlisten(lst)
