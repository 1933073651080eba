"""Typed settings of every service: pydantic-settings, nested groups, ``LUNAA__...`` variables."""

from __future__ import annotations

import json
import os
import re
import socket
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from services.common.cue_thresholds import CueThresholds
from services.common.ids import ShortName

#: The endpoint ``lunaa up`` listens on (Zenoh's default port, loopback only).
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def _endpoints(value: Any) -> Any:
    # Allow "tcp/a:1,tcp/b:2" from a CLI flag or env var as well as a JSON list.
    if isinstance(value, str):
        if value.lstrip().startswith("["):
            return json.loads(value)
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


Endpoints = Annotated[list[str], NoDecode]


class ZenohSettings(BaseModel):
    """How a service joins the Zenoh network (see docs/OPERATIONS.md)."""

    mode: Literal["peer", "client", "router"] = "client"
    """Zenoh mode: ``client`` (default) talks only through the router and opens no port."""
    connect: Endpoints = Field(default_factory=lambda: [DEFAULT_ROUTER_ENDPOINT])
    """Endpoints to connect to, e.g. ``tcp/10.0.0.5:7447``; default is the ``lunaa up`` router."""
    listen: Endpoints = Field(default_factory=list)
    """Endpoints to listen on (empty: Zenoh's default for the mode)."""
    multicast_scouting: bool = False
    """UDP multicast discovery; off so a session never joins a neighbouring lab by accident."""
    gossip_scouting: bool = True
    """Peers learn about each other through the router (Zenoh default)."""
    connect_timeout_ms: int | None = None
    """``connect/timeout_ms``; -1 retries forever, None keeps Zenoh's default for the mode."""
    exit_on_failure: bool | None = None
    """``connect/exit_on_failure``; None keeps Zenoh's default for the mode."""
    open_timeout_s: float = Field(default=30.0, ge=0)
    """How long :func:`services.common.bus.open_session` retries when no router answers yet
    (a client cannot open without one)."""
    config_file: Path | None = None
    """A Zenoh JSON5 config to start from (TLS, user/password, access control); the fields above
    override it."""

    _split_connect = field_validator("connect", "listen", mode="before")(_endpoints)


class LearnerSettings(BaseModel):
    """The learner node."""

    advice_timeout_ms: float | None = None
    """Overrides the protocol's advice timeout when set."""
    certainty_wait_ms: float = 250.0
    """How long to wait for cue_fusion's certainty after advice before using b_i = 1."""
    max_sessions: int = Field(default=10_000, gt=0)
    """Concurrent sessions one learner process holds (a start beyond: rejected)."""


_CHANNEL_KEY = re.compile(r"^(AU\d\d|confidence|success)$")


def check_channels(value: dict[str, int] | None) -> dict[str, int] | None:
    """A channel map's keys are ``AUxx``, ``confidence`` or ``success``; its values channel
    indexes (>= 0)."""
    if value is None:
        return None
    for key, idx in value.items():
        if not _CHANNEL_KEY.match(key):
            raise ValueError(f"LSL channel map key {key!r}: AUxx (e.g. AU12), confidence or "
                             "success")
        if idx < 0:
            raise ValueError(f"LSL channel map {key}: channel {idx} must be >= 0")
    if not any(k.startswith("AU") for k in value):
        raise ValueError("LSL channel map names no AUxx channel")
    return value


class FaceStreamSettings(BaseModel):
    """Where cue_fusion reads facial action units from LSL (instead of an OpenFace CSV)."""

    stream: str | None = None
    """Name of the LSL stream of AU intensities (None: no LSL input)."""
    channels: dict[str, int] | None = None
    """``AUxx`` / ``confidence`` / ``success`` -> channel index; None: from the stream's own
    channel labels (``AU12`` or ``AU12_r``, ``confidence``, ``success``)."""

    @field_validator("channels")
    @classmethod
    def _channels(cls, value: dict[str, int] | None) -> dict[str, int] | None:
        return check_channels(value)


class CueFusionSettings(CueThresholds):
    """The cue_fusion node: the study's :class:`CueThresholds` of Eq. (4)-(7) (their fields and
    defaults, declared once there) and where to read OpenFace output."""

    # Settings groups are plain models (unknown keys ignored, mutable), not frozen thresholds.
    model_config = ConfigDict(frozen=False, extra="ignore")

    openface_csv: Path | None = None
    """An OpenFace 2.0 CSV to tail (live) or import."""
    max_sessions: int = Field(default=10_000, gt=0)
    """Sessions one cue_fusion process keeps a face buffer for (beyond: the least recently
    heard of is dropped, and counted)."""
    lsl: FaceStreamSettings = Field(default_factory=FaceStreamSettings)
    """An LSL stream of AU intensities to read instead (``LUNAA__CUE_FUSION__LSL__STREAM``,
    ``..._LSL__CHANNELS='{"AU12": 3}'``; services/lsl/inlet.py)."""

    @model_validator(mode="after")
    def _one_face_source(self) -> CueFusionSettings:
        if self.openface_csv is not None and self.lsl.stream:
            raise ValueError("cue_fusion reads faces from an OpenFace CSV or an LSL stream, "
                             "not both (openface_csv and lsl.stream are set)")
        return self

    def thresholds(self) -> CueThresholds:
        """The thresholds alone, as the cue maths takes them."""
        fields = set(CueThresholds.model_fields)
        return CueThresholds.model_validate(self.model_dump(include=fields))


class RobotSimSettings(BaseModel):
    """The robot_sim node."""

    max_sessions: int = Field(default=1000, gt=0)
    """Concurrent sessions one robot_sim process plays (a start beyond: rejected)."""
    sim: Literal["logic", "pybullet"] = "pybullet"
    """``logic`` skips the physics (fast tests); ``pybullet`` runs the scene headless."""
    camera: bool = True
    """Publish a camera image of every state the robot enters (before the state)."""
    camera_width: int = Field(default=640, gt=0, le=4096)
    """Camera image width in pixels (640x480 reads well on a 10-inch tablet)."""
    camera_height: int = Field(default=480, gt=0, le=4096)
    camera_encoding: Literal["png", "jpeg"] = "jpeg"
    """JPEG is about a sixth of the PNG at 640x480 (the logic schematic is small either way)."""
    jpeg_quality: int | None = Field(default=None, ge=1, le=95)
    """None: the renderer's default (``services/robot_sim/render.py``)."""
    action_pace_s: float | None = Field(default=None, ge=0)
    """Overrides the protocol's ``motion.action_pace_s`` when set (0: actions at once, e.g. for
    tests and simulations; a pace only applies while the camera is on)."""
    motion_frames: int | None = Field(default=None, ge=0, le=12)
    """Overrides the protocol's ``motion.frames`` when set."""


def _default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    return f"{host or 'host'}-{os.getpid()}"


class Settings(BaseSettings):
    """All settings; environment ``LUNAA__ZENOH__MODE=client``, ``LUNAA__ROBOT_SIM__SIM=logic``."""

    model_config = SettingsConfigDict(env_prefix="LUNAA__", env_nested_delimiter="__",
                                      extra="ignore")

    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    learner: LearnerSettings = Field(default_factory=LearnerSettings)
    cue_fusion: CueFusionSettings = Field(default_factory=CueFusionSettings)
    robot_sim: RobotSimSettings = Field(default_factory=RobotSimSettings)
    instance: str = Field(default_factory=_default_instance)
    """Instance chunk of the liveliness token ``lunaa/v1/services/<service>/<instance>``."""
    station: ShortName | None = None
    """robot_sim, cue_fusion: the station (booth) this instance serves (``--station``,
    ``LUNAA__STATION``); it serves only sessions started there. None: the default single-booth
    stack (sessions started without a station)."""
    protocol_dir: Path | None = None
    """A lab's own protocol directory (also ``LUNAA_PROTOCOL_DIR``)."""
    log_level: str = "INFO"


def load_settings(*, connect: list[str] | str | None = None, listen: list[str] | str | None = None,
                  mode: str | None = None, **groups: Any) -> Settings:
    """Environment settings with command-line overrides on top (None = not given).

    ``groups`` are nested dicts, e.g. ``robot_sim={"sim": "logic"}``; they are merged into the
    environment's values, not replacing the whole group.
    """
    zenoh: dict[str, Any] = dict(groups.pop("zenoh", {}) or {})
    for name, value in (("connect", connect), ("listen", listen), ("mode", mode)):
        if value is not None:
            zenoh[name] = value
    if zenoh:
        groups["zenoh"] = zenoh
    base = Settings()
    merged = base.model_dump()
    for name, value in groups.items():
        if isinstance(value, dict) and isinstance(merged.get(name), dict):
            merged[name].update(value)
        else:
            merged[name] = value
    return Settings.model_validate(merged)
