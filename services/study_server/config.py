"""Typed settings of the study server (database, token, Zenoh, limits, pages)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field

from services.common.defaults import DEFAULT_DB_URL
from services.common.defaults import TOKEN_ENV as TOKEN_ENV  # re-exported
from services.common.defaults import TOKEN_HANDED_OVER_ENV as TOKEN_HANDED_OVER_ENV
from services.common.settings import ZenohSettings
from services.lsl.settings import MarkerSettings

#: The static pages (tablet.html, visit.html, dashboard/index.html, assets) shipped beside the
#: services.
WEB_DIR = Path(__file__).resolve().parents[2] / "web_tablet"


class ServerSettings(BaseModel):
    """Everything ``create_app`` needs; ``lunaa serve`` fills it from flags and environment."""

    db_url: str = DEFAULT_DB_URL
    """SQLAlchemy URL of the study database (SQLite file or PostgreSQL)."""
    token: str = Field(min_length=16, max_length=256)
    """Experimenter Bearer token (``LUNAA_EXPERIMENTER_TOKEN``, else the one kept beside the
    database, else generated, kept there and printed: ``services/study_server/token.py``)."""
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    protocol_dir: Path | None = None
    """A lab's own protocol directory, searched beside the built-in protocols."""
    study_dir: Path | None = None
    """A lab's own study directory (besides ``$LUNAA_STUDY_DIR`` and the built-in studies)."""
    web_dir: Path = WEB_DIR
    allowed_origins: list[str] = Field(default_factory=list)
    """Extra WebSocket origins (``http://tablet-host:8000``); the server's own origin always is."""
    public_url: str | None = None
    """Base of the ``tablet_url`` returned to experimenters; None: the URL the request came to."""
    max_body_bytes: int = Field(default=64 * 1024, gt=0)
    """Largest HTTP request body accepted (413 above)."""
    max_frame_bytes: int = Field(default=16 * 1024, gt=0)
    """Largest WebSocket frame a page may send (error frame and close 1009 above)."""
    replay_events: int = Field(default=500, ge=0)
    """Committed events replayed to a dashboard WebSocket when it connects."""
    ack_timeout_s: float = Field(default=5.0, gt=0)
    """How long a tablet waits for its advice to be committed before an error frame."""
    record_camera: bool = False
    """Keep the camera frames the participant saw (the robot's scene; no face image exists in
    the system) in the database, so the dashboard can step through them afterwards
    (``lunaa serve --record-camera``, or ``LUNAA_RECORD_CAMERA=1``). Off: metadata only."""
    lsl: MarkerSettings = Field(default_factory=MarkerSettings)
    """LSL marker outlets of the recorded events (``lunaa serve --lsl``, ``LUNAA_LSL=1``;
    services/lsl/outlet.py says why they are the study server's)."""
    picture_wait_ms: float = Field(default=3000.0, ge=0)
    """How long a tablet waits for the camera frame of an advice request before it shows the
    options without it (a robot without camera); the advice records which picture was shown."""
    client_queue: int = Field(default=2000, gt=0)
    """Frames buffered per WebSocket client; a client that falls this far behind is dropped."""
    failure_limit: int = Field(default=20, gt=0)
    """Failed join codes, and failed experimenter tokens, allowed per client address in
    ``failure_window_s``; above, that address gets 429 with Retry-After (valid tries too)."""
    failure_window_s: float = Field(default=60.0, gt=0)
    start_resend_s: float = Field(default=5.0, ge=0)
    """A session this server started whose learner has not answered a state (no advice request
    nor action recorded) this long after its start gets the same start put again (a start or a
    first state lost when many sessions start at once: docs/PROTOCOL.md §5), then after twice
    as long, and so on (``LUNAA_START_RESEND_S``; 0: never)."""
    start_resend_tries: int = Field(default=3, ge=0)
    """Starts put again per session at most; then the server logs an ERROR and gives up."""
