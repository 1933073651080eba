"""FrameWriter (api/routes/_ws.py): a page's frames, several in one write straight to uvicorn's
transport, reach a real websockets client exactly as one ASGI send per frame delivers them."""

from __future__ import annotations

from fastapi import WebSocket
from websockets.sync.client import connect

from services.study_server.api.routes._ws import FrameWriter

from .conftest import ThreadServer

#: Payload lengths around each header form of RFC 6455 (7-bit, 16-bit, 64-bit length).
SIZES = (0, 1, 125, 126, 127, 65535, 65536, 200_000)


def frames() -> list[str | bytes]:
    out: list[str | bytes] = []
    for n in SIZES:
        out.append(bytes(range(256)) * (n // 256) + bytes(range(n % 256)))
        out.append("t" * n)
    out.append("é" * 40_000)  # 80,000 bytes of UTF-8: the length is the bytes', not the str's
    out.append('{"type":"status","status":"running"}')
    return out


def test_frames_in_one_write_reach_the_client_as_sent(server: ThreadServer) -> None:
    """Through create_app's own middleware (the study server's sockets): the frames go in one
    write (the writer is on its fast path), then the same frames one ASGI send each; the
    client reads both runs identically, in order, text as text and binary as binary."""
    sent = frames()
    seen: dict[str, bool] = {}

    async def route(ws: WebSocket) -> None:
        await ws.accept()
        writer = FrameWriter(ws)
        seen["fast"] = writer.fast
        await writer.send(sent)
        writer._proto = None  # the per-frame path, for the same frames
        assert not writer.fast
        await writer.send(sent)
        await ws.close()

    server.app.add_api_websocket_route("/ws/test-frame-writer", route)
    url = server.url.replace("http://", "ws://") + "/ws/test-frame-writer"
    with connect(url, max_size=2**20, open_timeout=10) as client:
        got = [client.recv(timeout=10) for _ in range(2 * len(sent))]
    assert seen["fast"] is True
    assert [type(f) for f in got] == [type(f) for f in sent] * 2
    assert got == sent + sent
