"""Study server fixtures: a real Zenoh router, a real uvicorn server on a free port, clients."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import httpx
import pytest
import uvicorn
import zenoh
from websockets.sync.client import ClientConnection, connect

from services.common import bus
from services.common.keys import build_key
from services.common.messages import Message
from services.common.polling import free_port, wait_until
from services.common.settings import ZenohSettings
from services.study_server.cli import websocket_options
from services.study_server.config import ServerSettings
from services.study_server.frames import page_frame
from services.study_server.main import create_app

if TYPE_CHECKING:
    from tests.conftest import Databases

TOKEN = "test-token-0123456789abcdef"


def zsettings(endpoint: str) -> ZenohSettings:
    return ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False)


class ThreadServer:
    """create_app(settings) served by uvicorn in a thread (the real server, in-process)."""

    def __init__(self, settings: ServerSettings) -> None:
        self.settings = settings
        self.port = free_port()
        self.app = create_app(settings)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                **websocket_options(settings.max_frame_bytes))
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        wait_until(lambda: self.server.started, 20, "uvicorn to start")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def origin(self) -> str:
        return self.url

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(20)


@pytest.fixture(scope="module")
def server(router: str, db_backend: Databases) -> Iterator[ThreadServer]:
    """One study server per module and backend (a SQLite file, a PostgreSQL database)."""
    url = db_backend.new_url()
    settings = ServerSettings(db_url=url, token=TOKEN, zenoh=zsettings(router),
                              max_frame_bytes=4096, max_body_bytes=8192, ack_timeout_s=5.0,
                              failure_limit=1000,  # the auth tests fail on purpose, often
                              start_resend_s=0)  # their starts reach no robot: no state comes
    srv = ThreadServer(settings)
    yield srv
    srv.stop()
    db_backend.drop(url)


@pytest.fixture()
def api(server: ThreadServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {TOKEN}"},
                      timeout=10) as c:
        yield c


@pytest.fixture(scope="module")
def peer(router: str) -> Iterator[zenoh.Session]:
    """The test's own Zenoh session: plays the learner and observes the server's messages."""
    with bus.open_session(zsettings(router)) as z:
        yield z


class Collector:
    """Every valid message on a key expression, decoded."""

    def __init__(self, z: zenoh.Session, key_expr: str, router: str) -> None:
        self.items: queue.Queue[Message] = queue.Queue()
        self.rejects = bus.RejectCounter("test")
        self.sub = bus.subscribe(z, key_expr, lambda _k, m: self.items.put(m), self.rejects)
        routed(router, key_expr)

    def get(self, pred: Callable[[Message], bool] = lambda m: True,
            timeout: float = 10.0) -> Message:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("no matching message on Zenoh")
            try:
                m = self.items.get(timeout=left)
            except queue.Empty:
                continue
            if pred(m):
                return m

    def close(self) -> None:
        self.sub.undeclare()


def routed(router: str, key_expr: str) -> None:
    """Wait until the router at ``router`` knows a subscription on ``key_expr``: a publisher of
    a probe session on a key it covers matches it (one of the subscriber's own session would
    match at once, before the router knows)."""
    with bus.open_session(zsettings(router)) as probe:
        bus.wait_matched(probe, key_expr.replace("**", "probe").replace("*", "probe"))


def publish_when_recorded(z: zenoh.Session, message: Message, timeout: float = 10.0) -> None:
    """Publish once a subscriber (the server's recorder) matches the message's key."""
    bus.wait_matched(z, build_key(message.session_id, message.topic), timeout)
    bus.send(z, message)


def new_session(api: httpx.Client, code: str, protocol: str = "ex1a",
                **extra: Any) -> dict[str, Any]:
    r = api.post("/api/participants", json={"code": code})
    assert r.status_code == 201, r.text
    body = {"participant_id": r.json()["id"], "protocol": protocol, "seed": 3, **extra}
    r = api.post("/api/sessions", json=body)
    assert r.status_code == 201, r.text
    return dict(r.json())


def tablet(base_url: str, join_code: str, origin: str | None = None,
           device: str = "test-tablet", **kw: Any) -> ClientConnection:
    """The tablet WebSocket of ``join_code`` as device ``device`` (one device per session)."""
    ws_url = base_url.replace("http://", "ws://") + f"/ws/tablet/{join_code}?device={device}"
    return connect(ws_url, origin=origin or base_url, open_timeout=10, **kw)  # type: ignore[arg-type]


def dashboard(base_url: str, session_id: str, token: str = TOKEN, origin: str | None = None,
              **kw: Any) -> ClientConnection:
    """The dashboard's live socket of one session, authenticated as the page does it: the
    token in the first frame (never in the URL)."""
    ws_url = base_url.replace("http://", "ws://").replace("https://", "wss://")
    ws = connect(f"{ws_url}/ws/sessions/{session_id}", origin=origin or base_url,
                 open_timeout=10, **kw).__enter__()  # type: ignore[arg-type]
    ws.send(json.dumps({"type": "auth", "token": token}))
    return ws


def recv_json(ws: ClientConnection, want: str | None = None,
              timeout: float = 10.0) -> dict[str, Any]:
    """The next frame (of type ``want``, skipping others)."""
    deadline = time.monotonic() + timeout
    while True:
        frame = page_frame(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        if want is None or frame.get("type") == want:
            return dict(frame)
