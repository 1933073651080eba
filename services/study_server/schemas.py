"""REST schemas (XCreate / XPublic) of the study server."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

#: Largest integer a request may carry: ids and sequence numbers are 64-bit columns, so a
#: bigger one is a 422 (not a 500 from the database driver).
from services.common.ids import MAX_ID_LENGTH as MAX_ID_LENGTH
from services.common.ids import SESSION_ID_PATTERN as ID_PATTERN
from services.common.ids import ShortName
from services.common.messages import INT64_MAX, PROTOCOL_NAME_PATTERN

ParticipantCode = Annotated[str, Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_-]+$",
                                       description="Pseudonymous code, no names")]
Name = ShortName
#: Path parameter of a session id (the Zenoh key chunk; used in the export file name), at most
#: MAX_ID_LENGTH characters.
SESSION_ID_PATTERN = ID_PATTERN
JOIN_CODE_PATTERN = r"^[A-Za-z0-9]{8}$"
StationName = Annotated[ShortName, Field(description="A station (booth), e.g. booth-a")]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ParticipantCreate(_In):
    code: ParticipantCode
    study_id: int | None = Field(default=None, ge=1, le=INT64_MAX)
    kind: Literal["real", "simulated"] = "real"
    """``simulated`` for ``lunaa simulate``'s participants (replay, analyze and export filter)."""


class ParticipantPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    code: str
    study_id: int | None
    kind: str
    created_at: datetime


class SessionCreate(_In):
    participant_id: int = Field(ge=1, le=INT64_MAX)
    protocol: Annotated[str, Field(min_length=1, max_length=64, pattern=PROTOCOL_NAME_PATTERN,
                                   description="Name of a protocol file (GET /api/protocols)")]
    variant: Name | None = None
    """None: the protocol's default variant."""
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    station: StationName | None = None
    """The station (booth) the session runs at (GET /api/stations); None: the default
    single-booth stack, or named at start."""


class SessionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    participant_id: int
    protocol: str
    variant: str
    seed: int
    status: str
    join_code: str
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None
    last_seq: int
    participant_kind: str = "real"
    """The participant's kind, ``real`` or ``simulated`` (the dashboard marks simulated ones)."""
    station: str | None = None
    learner: str | None = None
    """The learner instance serving the session (assigned at start, again at a resume when it
    is gone)."""
    tablet_url: str = ""
    commands: list[str] = Field(default_factory=list)
    """The control commands the session accepts in its status now (``POST .../{command}``)."""
    active: bool = False
    """Running or paused: it holds its station and its learner (``ACTIVE_STATUSES``)."""
    final: bool = False
    """Stopped or finished: nothing more happens to it (``FINAL_STATUSES``); pages read these
    two instead of listing statuses themselves."""


class ControlRequest(_In):
    """Optional body of start/pause/resume/stop."""

    run: int | None = Field(default=None, ge=0, le=INT64_MAX)
    station: StationName | None = None
    """With ``start``: the station to run at, when the session was created without one."""


class EventPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    seq: int
    mono_ns: int
    wall_ms: float
    topic: str
    payload: dict[str, Any]


class CameraFramePublic(BaseModel):
    """One recorded camera frame of a session (the image: ``GET .../frames/{seq}``)."""

    seq: int
    wall_ms: float
    episode: int
    step: int
    motion: bool = False
    """One of the in-between frames of an arm motion (else: the state's frame)."""
    width: int
    height: int
    encoding: str
    stored: bool
    """Whether the image is in the database (the server ran with ``--record-camera``)."""


class ProtocolPublic(BaseModel):
    name: str
    title: str = ""
    description: str = ""
    instructions: str = ""
    feedback: bool = False
    may_reject: bool = False
    default_variant: str
    """The variant a session of this protocol gets when its start names none."""
    detail: dict[str, Any] = Field(default_factory=dict)
    """The whole protocol file, validated."""


class PlayPublic(BaseModel):
    """A running play (``lunaa play``): its session and what it plays."""

    session_id: str
    """The play's own session (``play-...``), watched at ``/ws/sessions/<session_id>``."""
    source_session: str
    """The recorded session it republishes."""
    protocol: str
    events: int = 0
    """Messages it has published so far."""


class StationPublic(BaseModel):
    """One station: its live services and whether a session holds it."""

    name: str
    services: dict[str, list[str]] = Field(default_factory=dict)
    """Service (``robot_sim``, ``cue_fusion``) -> its live instances at the station."""
    busy: bool = False
    session_id: str | None = None
    """The session running or paused there."""
    ready: bool = False
    """A session may start here now (the rules of a start: free, one live robot, at most one
    face feed)."""
    reason: str | None = None
    """Why not, when not ``ready``: the refusal a start would answer."""
    short_reason: str | None = None
    """The same in a few words (``busy``, ``no robot``, ``2 face feeds``), for a list."""


class LearnerPublic(BaseModel):
    """One live learner of the pool and the sessions it serves."""

    instance: str
    sessions: list[str] = Field(default_factory=list)


StepIndex = Annotated[int, Field(ge=0, le=1000, description="The visit's step the page shows")]
AnswerValue = Annotated[str, Field(max_length=4000)] | int | float | list[
    Annotated[str, Field(max_length=64)]] | None


class VisitCreate(_In):
    """Enrol a participant (created if the code is new) at a station."""

    code: ParticipantCode
    kind: Literal["real", "simulated"] = "real"
    station: StationName | None = None


class VisitContinue(_In):
    station: StationName | None = None
    """Move the visit to this station (its next run starts there)."""


class VisitEnd(_In):
    reason: Annotated[str, Field(max_length=200)] = ""


class VisitWithdraw(VisitEnd):
    delete_data: bool = False
    """Also delete the participant's records (as ``DELETE /api/participants/{id}``)."""


class ConsentAnswer(_In):
    step_index: StepIndex
    version: Annotated[str, Field(min_length=1, max_length=64)]
    given: bool


class QuestionnaireAnswers(_In):
    step_index: StepIndex
    answers: Annotated[dict[Annotated[str, Field(max_length=64)], AnswerValue],
                       Field(max_length=200)]


class RunBegin(_In):
    step_index: StepIndex
