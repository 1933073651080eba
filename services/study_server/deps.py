"""FastAPI dependencies as typed aliases: settings, database session, bridge, experimenter auth."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from services.study_server.bridge import Bridge
from services.study_server.config import ServerSettings
from services.study_server.stations import Roster

_bearer = HTTPBearer(auto_error=False, description="The experimenter token")


def get_settings(request: Request) -> ServerSettings:
    settings: ServerSettings = request.app.state.settings
    return settings


def get_db(request: Request) -> Iterator[Session]:
    with request.app.state.session_factory() as db:
        yield db


def get_bridge(request: Request) -> Bridge:
    bridge: Bridge = request.app.state.bridge
    return bridge


def get_roster(request: Request) -> Roster:
    """The live stations and learners (503 before the bus is open)."""
    roster: Roster | None = request.app.state.bridge.roster
    if roster is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the bus is not open yet")
    return roster


def token_ok(settings: ServerSettings, given: str | None) -> bool:
    """Constant-time comparison of a presented token with the experimenter token."""
    if not given:
        return False
    return secrets.compare_digest(given.encode(), settings.token.encode())


def client_address(conn: Request | WebSocket) -> str:
    return conn.client.host if conn.client else "unknown"


def too_many_failures(limiter: Any, addr: str) -> HTTPException | None:
    """429 with Retry-After while ``addr`` is over the failure limit, else None."""
    wait = limiter.retry_after(addr)
    if wait is None:
        return None
    return HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                         f"too many failed attempts from this address; retry in {wait} s",
                         headers={"Retry-After": str(wait)})


def require_experimenter(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    limiter, addr = request.app.state.token_limiter, client_address(request)
    blocked = too_many_failures(limiter, addr)
    if blocked is not None:
        raise blocked
    if creds is None or not token_ok(get_settings(request), creds.credentials):
        if creds is not None:  # a wrong token, not a page that has none yet
            limiter.fail(addr)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            "missing or wrong experimenter token (Authorization: Bearer ...)",
                            headers={"WWW-Authenticate": "Bearer"})


def origin_ok(ws: WebSocket, settings: ServerSettings) -> bool:
    """Same-origin (Origin's host:port is the Host the socket came to) or explicitly allowed."""
    origin = ws.headers.get("origin")
    if not origin:
        return False
    if origin.rstrip("/") in {o.rstrip("/") for o in settings.allowed_origins}:
        return True
    host = ws.headers.get("host")
    scheme = "https" if ws.url.scheme == "wss" else "http"
    return host is not None and origin == f"{scheme}://{host}"


def ws_state(ws: WebSocket) -> tuple[ServerSettings, Any, Bridge]:
    st = ws.app.state
    return st.settings, st.session_factory, st.bridge


SettingsDep = Annotated[ServerSettings, Depends(get_settings)]
DbDep = Annotated[Session, Depends(get_db)]
BridgeDep = Annotated[Bridge, Depends(get_bridge)]
RosterDep = Annotated[Roster, Depends(get_roster)]
Experimenter = Depends(require_experimenter)
