"""Builds the study server's FastAPI app: lifespan (database, Zenoh, recorder), routers, pages."""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from services.study_server import errors
from services.study_server.api.routes import (
    dashboard,
    pages,
    participants,
    plays,
    protocols,
    sessions,
    stations,
    studies,
    system,
    tablet,
    variants,
    visit,
)
from services.study_server.config import ServerSettings
from services.study_server.guards import FailureLimiter, TabletSeats


class BodyLimit:
    """ASGI middleware: 413 for an HTTP body above ``max_bytes`` (declared or streamed)."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._reject(send)
            return
        seen, refused = 0, False

        async def limited() -> Any:
            # Past the limit: answer 413 now and tell the app the client has gone.
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    refused = True
                    await self._reject(send)
                    return {"type": "http.disconnect"}
            return msg

        async def guarded(msg: Any) -> None:
            if not refused:
                await send(msg)

        await self.app(scope, limited, guarded)

    async def _reject(self, send: Any) -> None:
        body = json.dumps(errors.body(f"request body larger than the limit of {self.max_bytes} "
                                      "bytes", errors.ApiErrorCode.TOO_LARGE)).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class SecurityHeaders:
    """ASGI middleware: no framing, no MIME sniffing, no Referer (tablet URLs carry join codes);
    and cross-origin isolation (COOP + COEP: the pages load only same-origin scripts, styles,
    sockets and data:/blob: pictures), which gives their clocks the fine resolution:
    ``performance.now()`` and event times to 5 us rather than 100 us, paint times unrounded
    rather than to 4 ms (the RT bound, docs/PROTOCOL.md "Timing of an advice"). Not on FastAPI's
    /docs and /redoc pages, which load their scripts from a CDN."""

    HEADERS = [(b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff"),
               (b"referrer-policy", b"no-referrer")]
    ISOLATION = [(b"cross-origin-opener-policy", b"same-origin"),
                 (b"cross-origin-embedder-policy", b"require-corp")]
    NOT_ISOLATED = ("/docs", "/redoc")

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        extra = self.HEADERS if str(scope.get("path", "")).startswith(self.NOT_ISOLATED) \
            else [*self.HEADERS, *self.ISOLATION]

        async def with_headers(msg: Any) -> None:
            if msg["type"] == "http.response.start":
                msg = {**msg, "headers": [*msg.get("headers", []), *extra]}
            await send(msg)

        await self.app(scope, receive, with_headers)


class RedactToken(logging.Filter):
    """Hide ``token=...`` of dashboard WebSocket URLs in uvicorn's log lines."""

    _TOKEN = re.compile(r"(token=)[^&\s\"']+")

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if "token=" in text:
            record.msg, record.args = self._TOKEN.sub(r"\1<redacted>", text), None
        return True


def redact_uvicorn_logs() -> None:
    for name in ("uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactToken) for f in logger.filters):
            logger.addFilter(RedactToken())


def create_app(settings: ServerSettings,
               on_started: Callable[[], object] | None = None) -> FastAPI:
    """The app; its lifespan opens the database (migrated), Zenoh and the recorder, then calls
    ``on_started`` (``lunaa serve``: :func:`~services.common.heap.freeze_startup_heap`)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from services.common import bus
        from services.study_server.bridge import Bridge
        from storage.db import init_db, session_factory

        redact_uvicorn_logs()  # after uvicorn configured its loggers
        engine = init_db(settings.db_url)
        app.state.session_factory = session_factory(engine)
        z = bus.open_session(settings.zenoh)
        bridge = Bridge(z, app.state.session_factory, client_queue=settings.client_queue,
                        protocol_dir=settings.protocol_dir,
                        record_camera=settings.record_camera)
        bridge.start(asyncio.get_running_loop())
        app.state.bridge = bridge
        from services.study_server.plays import Plays
        from services.study_server.resend import StartResender

        resender = StartResender(bridge.publish, app.state.session_factory,
                                 after_s=settings.start_resend_s,
                                 tries=settings.start_resend_tries)
        bridge.recorder.on_committed(resender.on_committed)
        resender.start()
        app.state.start_resender = resender
        app.state.plays = Plays(z, asyncio.get_running_loop(), bridge.offer_events,
                                bridge.rejects)
        markers = None
        if settings.lsl.enabled:  # before any session can start: every event gets its marker
            from services.lsl.outlet import MarkerPublisher

            roster = bridge.roster
            assert roster is not None  # made by bridge.start() above
            markers = MarkerPublisher(app.state.session_factory, settings.lsl,
                                      stations=lambda: sorted(roster.live_stations()))
            bridge.recorder.on_committed_timed(markers.on_committed)
        app.state.lsl_markers = markers
        tablet.warm_tablet_rules(settings.protocol_dir)  # before the first tablet joins
        if on_started is not None:
            on_started()
        try:
            yield
        finally:
            app.state.plays.close()
            resender.close()
            bridge.close()
            if markers is not None:  # after the recorder's last commit
                markers.close()
            z.close()
            engine.dispose()

    app = FastAPI(title="LUNAA study server", version="1", lifespan=lifespan,
                  description="Experimenter REST (Bearer token), tablet and dashboard "
                              "WebSockets, bridged to the LUNAA Zenoh services.")
    app.state.settings = settings
    errors.install(app)  # every error body carries a machine-readable code
    app.state.join_limiter = FailureLimiter(settings.failure_limit, settings.failure_window_s)
    app.state.token_limiter = FailureLimiter(settings.failure_limit, settings.failure_window_s)
    app.state.tablet_seats = TabletSeats()
    for module in (participants, sessions, stations, protocols, variants, system, tablet,
                   dashboard, studies, visit, plays, pages):
        app.include_router(module.router)
    app.include_router(stations.learners_router)

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict[str, bool]:
        return {"ok": True}

    if settings.web_dir.is_dir():
        app.mount("/static", StaticFiles(directory=settings.web_dir), name="static")
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeaders)
    return app
