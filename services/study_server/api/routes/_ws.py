"""Shared WebSocket plumbing: refusing a socket, reading bounded frames, pumping a listener."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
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
#: Scope key of a WebSocket: the ASGI server's own ``send`` (main.py's ``RawSend`` middleware),
#: for :class:`FrameWriter`'s one write of several frames.
RAW_SEND = "lunaa.raw_send"
#: Queued items whose frames :func:`pump` sends in one write at most.
ITEMS_PER_WRITE = 32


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


class FrameWriter:
    """Sends a page's frames (text: ``str``, binary: ``bytes``), several in one write.

    Under uvicorn's ``websockets-sansio`` protocol without extensions (the study server turns
    permessage-deflate off, cli.py) the frames are made here and go to the socket's transport in
    one ``write``: no ASGI message, Starlette wrapper nor websockets frame object per frame,
    and one system call for what :func:`pump` took at once (at 50 tablets each frame sent cost
    about 70 us of the event loop, most of it the write). The bytes are those the protocol
    would send (RFC 6455: a final, unmasked frame per message). Anywhere else, or while the
    connection is not plainly open (closing, its transport paused by flow control), each frame
    goes through ``ws.send`` as before, which raises as before."""

    def __init__(self, ws: WebSocket) -> None:
        self.ws = ws
        proto = getattr(ws.scope.get(RAW_SEND), "__self__", None)
        self._proto = proto if _sansio_plain(proto) else None

    @property
    def fast(self) -> bool:
        """Whether frames go straight to the transport (uvicorn's sansio protocol)."""
        return self._proto is not None

    async def send(self, frames: list[str | bytes]) -> None:
        if not frames:
            return
        p = self._proto
        if p is not None and p.writable.is_set() and p.handshake_complete \
                and not p.close_sent and not p.disconnected and p.initial_response is None \
                and p.conn.state is _OPEN and not p.conn.expect_continuation_frame \
                and not p.transport.is_closing():
            parts: list[bytes] = []
            for f in frames:
                data = f.encode() if isinstance(f, str) else f
                parts += (_header(0x1 if isinstance(f, str) else 0x2, len(data)), data)
            p.transport.write(b"".join(parts))
            return
        for f in frames:
            await self.ws.send({"type": "websocket.send", "text": f} if isinstance(f, str)
                               else {"type": "websocket.send", "bytes": f})


def _header(opcode: int, n: int) -> bytes:
    """A final, unmasked frame's header (a server's: RFC 6455 §5.2)."""
    if n < 126:
        return bytes((0x80 | opcode, n))
    if n < 65536:
        return struct.pack("!BBH", 0x80 | opcode, 126, n)
    return struct.pack("!BBQ", 0x80 | opcode, 127, n)


def _sansio_plain(proto: Any) -> bool:
    """Whether ``proto`` is uvicorn's websockets-sansio protocol with no extension in use."""
    try:
        from uvicorn.protocols.websockets.websockets_sansio_impl import (
            WebSocketsSansIOProtocol,
        )
    except ImportError:  # uvicorn without the websockets library
        return False
    return isinstance(proto, WebSocketsSansIOProtocol) and not proto.conn.extensions


try:
    from websockets.protocol import State as _State

    _OPEN: Any = _State.OPEN
except ImportError:  # pragma: no cover - then no protocol is ever fast
    _OPEN = object()


async def pump(ws: WebSocket, lst: Listener, last_seq: int,
               on_event: Callable[[int, str, dict[str, Any]], list[dict[str, Any]]],
               on_status: Callable[[str], None] | None = None,
               on_live: Callable[[str, dict[str, Any]], list[dict[str, Any]]] | None = None,
               ) -> None:
    """Send what reaches ``lst``: committed events (after ``last_seq``) mapped by ``on_event``,
    live (not yet committed) messages mapped by ``on_live`` (dropped without it), camera frames
    and frames the receiver queued; close when the client fell behind. What is queued when the
    task wakes (up to :data:`ITEMS_PER_WRITE` items) is taken without a wait and its frames,
    in order, go in one write (:class:`FrameWriter`)."""
    queue = lst.queue
    out = FrameWriter(ws)
    frames: list[str | bytes] = []
    while True:
        item = queue.get_nowait() if queue.qsize() else await queue.get()
        for taken in range(1, ITEMS_PER_WRITE + 1):
            match item:
                case Overflow():
                    await out.send(frames)
                    await ws.close(code=TRY_AGAIN, reason="client too slow; reconnect")
                    return
                case Events(batch):
                    for seq, topic, payload in batch:
                        if seq <= last_seq:
                            continue
                        last_seq = seq
                        frames += map(frame_text, on_event(seq, topic, payload))
                case StatusChange(status):
                    if on_status is not None:
                        on_status(status)
                    frames.append(frame_text({"type": "status", "status": status}))
                case Live(topic, payload):
                    if on_live is not None:
                        frames += map(frame_text, on_live(topic, payload))
                case Camera(data):  # binary, as it came from the robot (docs/PROTOCOL.md §3)
                    frames.append(data)
                case Send(frame):
                    frames.append(frame_text(frame))
                case Close(code, reason):
                    await out.send(frames)
                    await ws.close(code=code, reason=reason)
                    return
            if taken == ITEMS_PER_WRITE or not queue.qsize():
                break
            item = queue.get_nowait()
        await out.send(frames)
        frames = []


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
