"""Shared WebSocket plumbing: refusing a socket, reading bounded frames, pumping a listener."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect
from pydantic_core import to_json

from services.study_server.bridge import (
    Camera,
    Close,
    Events,
    Listener,
    Live,
    Overflow,
    Send,
    StatusChange,
)
from services.study_server.frames import (
    AdviceFrame,
    ClockFrame,
    ErrorCode,
    FrameError,
    FrameTooBig,
    PingFrame,
    error,
    parse_frame,
)

log = logging.getLogger("services.study_server")
#: Close codes (RFC 6455 / IANA).
POLICY = 1008
TOO_BIG = 1009
TRY_AGAIN = 1013


async def refuse(ws: WebSocket, reason: str) -> None:
    """Close before accepting: the client sees HTTP 403 (reason logged, not leaked)."""
    await ws.close(code=POLICY, reason=reason[:120])


async def receive_text(ws: WebSocket) -> str | bytes | None:
    """The next frame's text (bytes for a binary frame); raise WebSocketDisconnect at the end."""
    msg = await ws.receive()
    if msg["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(msg.get("code", 1000))
    text = msg.get("text")
    return text if text is not None else msg.get("bytes")


def frame_text(frame: dict[str, Any]) -> str:
    """A frame as compact JSON text (pydantic-core's encoder: a fifth of ``json.dumps``'
    time, the same JSON; a page's frames are plain dicts of JSON values)."""
    return to_json(frame).decode()


async def send_frame(ws: WebSocket, frame: dict[str, Any]) -> None:
    """``ws.send_json(frame)``, encoded by :func:`frame_text`."""
    await ws.send({"type": "websocket.send", "text": frame_text(frame)})


async def pump(ws: WebSocket, lst: Listener, last_seq: int,
               on_event: Callable[[int, str, dict[str, Any]], list[dict[str, Any]]],
               on_status: Callable[[str], None] | None = None,
               on_live: Callable[[str, dict[str, Any]], list[dict[str, Any]]] | None = None,
               ) -> None:
    """Send what reaches ``lst``: committed events (after ``last_seq``) mapped by ``on_event``,
    live (not yet committed) messages mapped by ``on_live`` (dropped without it), camera frames
    and frames the receiver queued; close when the client fell behind."""
    queue = lst.queue
    while True:
        # what is queued is taken without a wait: one wake-up of the task sends it all
        item = queue.get_nowait() if queue.qsize() else await queue.get()
        match item:
            case Overflow():
                await ws.close(code=TRY_AGAIN, reason="client too slow; reconnect")
                return
            case Events(batch):
                for seq, topic, payload in batch:
                    if seq <= last_seq:
                        continue
                    last_seq = seq
                    for frame in on_event(seq, topic, payload):
                        await send_frame(ws, frame)
            case StatusChange(status):
                if on_status is not None:
                    on_status(status)
                await send_frame(ws, {"type": "status", "status": status})
            case Live(topic, payload):
                for frame in on_live(topic, payload) if on_live is not None else []:
                    await send_frame(ws, frame)
            case Camera(data):  # binary, as it came from the robot (docs/PROTOCOL.md §3)
                await ws.send({"type": "websocket.send", "bytes": data})
            case Send(frame):
                await send_frame(ws, frame)
            case Close(code, reason):
                await ws.close(code=code, reason=reason)
                return


def queue_error(lst: Listener, code: ErrorCode, detail: str, *,
                request_id: str | None = None) -> None:
    lst.offer(Send(error(code, detail, request_id=request_id)))


async def read_frames(ws: WebSocket, lst: Listener, sender: asyncio.Task[None], max_bytes: int,
                      handle: Callable[[AdviceFrame | ClockFrame | PingFrame], None], *,
                      dashboard: bool = False) -> None:
    """Read the client's frames until it leaves or ``sender`` stops, then stop ``sender``.

    Each frame is validated; ``handle`` gets the valid ones and may raise :class:`FrameError`.
    A bad frame gets an error frame (and a close when it was too large); the socket stays open.
    The read is awaited in this task (no task and no wait per frame): ``sender``'s end
    cancels it.
    """
    reader = asyncio.current_task()
    assert reader is not None
    reading = stopped = False

    def on_sender_done(_task: asyncio.Task[None]) -> None:
        nonlocal stopped
        if reading:  # this task waits for the client's next frame: it is woken to stop
            stopped = True
            reader.cancel()

    sender.add_done_callback(on_sender_done)
    try:
        while not sender.done() and not lst.overflow:
            reading = True
            try:
                text = await receive_text(ws)
            except asyncio.CancelledError:
                if stopped and reader.uncancel() == 0:
                    break  # cancelled by the sender's end only
                raise
            finally:
                reading = False
            try:
                handle(parse_frame(text, max_bytes=max_bytes, dashboard=dashboard))
            except FrameError as err:
                log.info("refused a frame (%s): %s", err.code, err)
                lst.offer(Send(err.frame()))
                if isinstance(err, FrameTooBig):
                    lst.offer(Close(TOO_BIG, "frame too large"))
    finally:
        sender.remove_done_callback(on_sender_done)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
