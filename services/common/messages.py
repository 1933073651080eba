"""Pydantic payload models of every LUNAA topic, the topic -> model table, encode and decode."""

from __future__ import annotations

import struct
import time
import uuid
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Final, Literal, Self, cast

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    model_validator,
)
from pydantic_core import PydanticCustomError, from_json

from services.common.ids import InstanceName, ProducerName, ShortName
from services.common.keys import InvalidKey, SessionKey, Topic, parse_key, validate_session_id

SCHEMA_VERSION: Final = 1
_WIRE: dict[str, bool] = {"wire": True}

#: Integers on the wire fit a signed 64-bit column (SQLite, PostgreSQL ``BIGINT``).
INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)
#: Every integer field is one of these (or has both bounds narrower): pydantic-core checks the
#: bounds (in Rust), on the wire and in code alike, a number sent as a string ("99...9") too.
#: Never give a field of these types a ``Field(ge=...)``: it would replace the type's bound.
Int64 = Annotated[int, Field(ge=INT64_MIN, le=INT64_MAX)]
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]
"""An episode, a step, a frame number: 0 or more, within 64 bits."""
SessionId = Annotated[str, AfterValidator(validate_session_id)]
ActionId = Annotated[int, Field(ge=0, le=INT64_MAX,
                                description="Index of an action in the env's Discrete space")]
StateId = Annotated[int, Field(ge=0, le=INT64_MAX,
                               description="Index of a state in the env's Discrete space")]
RequestId = ShortName
Unit = Annotated[float, Field(ge=0.0, le=1.0)]
Source = Literal["advice", "advice_module", "policy"]
#: Names of protocols (files in the protocol directory, without suffix): never a path.
PROTOCOL_NAME_PATTERN = r"^[a-z0-9][a-z0-9_\-]*$"
ProtocolName = Annotated[str, Field(min_length=1, max_length=64, pattern=PROTOCOL_NAME_PATTERN)]


def now_ms() -> float:
    """Wall-clock milliseconds since the Unix epoch."""
    return time.time() * 1000.0


def new_request_id() -> str:
    return uuid.uuid4().hex[:16]


class _NoVersion:
    """Default of ``schema_version`` until validated: tells a missing version from a given one."""

    def __repr__(self) -> str:
        return "<schema_version not given>"


_NO_VERSION: Final = _NoVersion()


def _version(value: Any, info: ValidationInfo) -> Any:
    # On the wire the version is mandatory; in code the default (1) may be relied on. A bool
    # would pass as 1 (JSON true). Runs once per model on that one field's value, so the rest
    # of the payload is validated by pydantic-core straight from the JSON bytes.
    if value is _NO_VERSION:
        if info.context is _WIRE:
            raise PydanticCustomError("bad_schema_version", "schema_version is missing")
        return SCHEMA_VERSION
    if isinstance(value, bool):
        raise PydanticCustomError("bad_schema_version", "schema_version must be an integer")
    return value


class Message(BaseModel):
    """Fields every payload carries. Unknown fields are ignored (see docs/PROTOCOL.md).

    NaN and Infinity are refused in every float, and every integer must fit 64 bits (the
    field types' bounds; :func:`decode` also refuses such an integer anywhere else in a
    payload, an unknown field or a float field included): such values cannot be stored or
    sent to pages as JSON."""

    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True,
                              allow_inf_nan=False)
    topic: ClassVar[Topic]

    schema_version: Annotated[Literal[1], BeforeValidator(_version)] = Field(
        default=cast(Literal[1], _NO_VERSION), validate_default=True)
    """Version of this contract; a breaking change bumps it (and the ``v1`` key chunk)."""
    session_id: SessionId
    """The study session the message belongs to; equals the key's session chunk."""
    timestamp_ms: float = Field(default_factory=now_ms)
    """Sender's wall clock when the message was made, ms since the Unix epoch."""

    @classmethod
    def model_construct(cls, _fields_set: set[str] | None = None, **values: Any) -> Self:
        # Not validated, so the default would stay the marker: the version is filled in here.
        values.setdefault("schema_version", SCHEMA_VERSION)
        return super().model_construct(_fields_set, **values)


#: A byte per byte value: 1 for an ASCII digit, else 0. ``raw.translate(_DIGITS)`` holding no
#: :data:`_LONG_RUN` proves that no integer of the JSON ``raw`` is beyond 64 bits (each has at
#: most 18 digits): well under a microsecond, in C, where walking the parsed payload in Python
#: takes several (:func:`decode`).
_DIGITS = bytes(1 if 0x30 <= b <= 0x39 else 0 for b in range(256))
#: 19 digits in a row: the shortest integer that may not fit 64 bits (2**63 has 19).
_LONG_RUN = b"\x01" * 19


def _has_huge_int(value: Any) -> bool:
    if isinstance(value, int):
        return not INT64_MIN <= value <= INT64_MAX
    if isinstance(value, dict):
        return any(_has_huge_int(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_huge_int(v) for v in value)
    return False


class Control(Message):
    """Experimenter -> all services: start / pause / resume / stop one session."""

    topic: ClassVar[Topic] = Topic.CONTROL
    command: Literal["start", "pause", "resume", "stop"]
    protocol: ProtocolName | None = None
    """Protocol name (``ex1a``, ``ex1b``, ``ex2`` or a lab's own file in the protocol
    directory); required for ``start``. A name, never a path: services look it up by name."""
    variant: str | None = None
    """Learner variant (``lunaa-bcr``, ``t-sc``, ...); None means the protocol's default."""
    seed: Int64 | None = None
    """Seed of the learner's and simulator's random draws; None means 0."""
    run: Count | None = None
    """Index into the protocol's ``runs`` to play (Ex.2: 0 familiarisation, 1-3); None: all."""
    participant_id: str | None = None
    episode: Count | None = None
    """With ``resume``: the episode the session is in (from the recorded states). A restarted
    robot_sim that has lost the session re-attaches there: it plays that episode again from its
    start. Ignored by a robot_sim that still holds the session."""
    station: ShortName | None = None
    """The station (booth) the session runs at: only that station's robot and face feed serve
    it (``lunaa service robot_sim --station NAME``); None: the instances without a station (the
    default single-booth stack)."""
    learner: InstanceName | None = None
    """The learner instance (its liveliness token's ``<instance>``) that serves the session;
    the others ignore it. None: every learner serves it (one learner, or none was live)."""
    replaces_learner: str | None = Field(default=None, max_length=128)
    """With ``resume``: the learner that served the session before and is gone. ``learner``
    takes the session over with empty tables (Q, H and trust start anew): analysis must know."""
    handover: Handover | None = None
    """With ``resume``: the step the session's robot waits on, from the record (the study
    server sets it on every resume). A learner that does not hold the session (restarted, or
    taking it over from a dead one) takes it up from here: the robot does not send its state
    again, and a pending advice request is answered under its own id. Ignored by a learner
    that holds the session, and by every other service."""

    @model_validator(mode="after")
    def _start_needs_protocol(self) -> Control:
        if self.command == "start" and not self.protocol:
            raise ValueError("command 'start' needs a protocol")
        if self.handover is not None:
            if self.command != "resume":
                raise ValueError("only a resume carries a handover")
            if self.handover.state.session_id != self.session_id:
                raise ValueError("the handover is of another session")
        return self


class State(Message):
    """robot_sim -> learner, tablet: the state the robot is in and which actions are possible."""

    topic: ClassVar[Topic] = Topic.STATE
    episode: Count
    step: Count
    state_id: StateId
    actions: list[ActionId] = Field(min_length=1)
    """Actions possible in this state (indices)."""
    action_names: list[str] = Field(default_factory=list)
    """Names of ``actions`` in the same order (e.g. ``GO-TO-BOX-1``), or empty."""
    state_name: str | None = None
    """Readable state, e.g. ``EMPTY/AT-HOME``."""
    object_id: str | None = None
    """Protocol id of the object being sorted in this episode (sorting task)."""
    run: Int64 | None = None
    phase: str | None = None
    """Protocol phase, e.g. ``familiarisation`` or ``run``."""

    @model_validator(mode="after")
    def _names_match(self) -> State:
        _check_options(self.actions, self.action_names, "actions", "action_names")
        return self


class AdviceRequest(Message):
    """learner -> tablet, cue_fusion: ask the human which action to take; ``options`` shown now."""

    topic: ClassVar[Topic] = Topic.ADVICE_REQUEST
    request_id: RequestId
    state_id: StateId
    options: list[ActionId] = Field(min_length=1)
    option_names: list[str] = Field(default_factory=list)
    state_name: str | None = None
    """Readable state (copied from the robot's ``state``), so a receiver needs no other topic:
    Zenoh orders messages per publisher only, and state and request come from two services."""
    episode: Count = 0
    step: Count = 0
    timeout_ms: float | None = Field(default=None, gt=0)
    """After this long without advice the learner acts on its own (protocol's advice timeout)."""

    @model_validator(mode="after")
    def _names_match(self) -> AdviceRequest:
        _check_options(self.options, self.option_names, "options", "option_names")
        return self


#: A time on the page's performance.now() clock (ms since its timeOrigin; up to a year).
PageTime = Annotated[float, Field(ge=0, le=3.2e10)]


class AdviceTimingFields(BaseModel):
    """The tablet's timing of one advice (docs/PROTOCOL.md "Timing of an advice"), all optional:
    older pages and the simulated participant send none. Page times are ``performance.now()``
    ms of the page (``page_time_origin_ms`` + a page time = the page's epoch ms)."""

    onset_source: Literal["paint", "frame"] | None = None
    """"paint": the onset is the buttons' paint (Element Timing); "frame": the
    requestAnimationFrame timestamp of the frame that inserted them (no paint reported)."""
    onset_frame_ms: PageTime | None = None
    """The rAF timestamp of the frame that inserted the options (page time)."""
    onset_paint_ms: PageTime | None = None
    """Element Timing ``renderTime`` of the last of the options' buttons to paint (page time)."""
    input_event_ms: PageTime | None = None
    """The input event's own ``timeStamp`` (page time): ``response_time_ms`` is this minus the
    onset in force."""
    input_event_type: Literal["pointerdown", "click"] | None = None
    """"pointerdown": the touch (or press) on the chosen button; "click": its click."""
    page_time_origin_ms: float | None = Field(default=None, ge=0)
    """The page's ``performance.timeOrigin`` (epoch ms on the page's clock)."""
    frame_interval_ms: float | None = Field(default=None, gt=0, le=1000)
    """The display's refresh interval as the page measured it (median frame interval)."""
    frames_dropped: int | None = Field(default=None, ge=0, le=100_000)
    """Frames missed in the 500 ms around the onset (up to the tap, if sooner)."""
    frames_dropped_after_onset: int | None = Field(default=None, ge=0, le=100_000)
    """Those of them from the onset frame on (250 ms): the ones that can delay its paint."""
    clock_resolution_ms: float | None = Field(default=None, ge=0, le=1000)
    """Smallest step of the page's ``performance.now()`` (its event timestamps alike)."""
    cross_origin_isolated: bool | None = None
    """The page was cross-origin isolated (finer clocks, unrounded paint times)."""
    clock_offset_ms: float | None = Field(default=None, ge=-1e13, le=1e13)
    """Server wall clock minus the page's epoch clock, the estimate in force at the tap."""
    clock_offset_bound_ms: float | None = Field(default=None, ge=0)
    """The true offset is within this many ms of ``clock_offset_ms``."""
    clock_drift_ppm: float | None = Field(default=None, ge=-1e6, le=1e6)
    """The page clock's rate against the server's (ppm; None until 30 s of samples)."""
    clock_samples: int | None = Field(default=None, ge=0, le=INT64_MAX)
    """Clock exchanges the estimate was chosen from."""


class Advice(Message, AdviceTimingFields):
    """tablet (human) -> learner, cue_fusion: the advised action for one request."""

    topic: ClassVar[Topic] = Topic.ADVICE
    request_id: RequestId
    action: ActionId
    response_time_ms: float = Field(ge=0)
    """Time from the options being shown to the advice being given (RT of Eq. 4), ms."""
    options_shown_at_ms: float | None = None
    """Wall clock (epoch ms) when the options appeared: start of the face window of Eq. (5)."""
    advisor: str | None = None
    """Who advised: ``tablet`` (a person on the tablet page), ``simulated`` (a simulated
    participant of ``lunaa simulate`` on the tablet socket), or another source's name."""
    # Set by the study server for the record (the recorder keeps only declared fields);
    # the services ignore them.
    client_sent_at_ms: float | None = None
    """Page's wall clock (epoch ms) when it sent the advice."""
    server_received_at_ms: float | None = None
    """Server's wall clock when the advice frame arrived (``timestamp_ms`` is when published)."""
    picture_episode: Count | None = None
    picture_step: Count | None = None
    """(episode, step) of the camera frame on screen when the options appeared; None: none."""
    # Set by the study server from the timing fields (services/timing/bound.py):
    rt_bound_ms: float | None = Field(default=None, ge=0)
    """The recorded RT is within this many ms of the RT from the options' paint to the input
    event (what the page can see; None without timing fields)."""
    onset_server_ms: float | None = None
    """The onset on the server's wall clock (epoch ms), through the page's clock offset."""
    onset_server_bound_ms: float | None = Field(default=None, ge=0)
    """... within this many ms (the offset's bound plus the onset's)."""


class FaceAUs(Message):
    """OpenFace adapter -> cue_fusion: one frame of facial action-unit intensities."""

    topic: ClassVar[Topic] = Topic.FACE_AUS
    frame: Count
    """OpenFace frame number."""
    capture_ms: float
    """Wall clock (epoch ms) when the frame was captured (OpenFace timestamp mapped to epoch)."""
    confidence: Unit
    success: bool
    intensities: dict[Annotated[str, Field(pattern=r"^AU\d\d$")], float]
    """AU intensity (OpenFace ``AUxx_r``, 0..5) keyed ``AU01``, ``AU02``, ..."""


class Certainty(Message):
    """cue_fusion -> learner: behavioural certainty b_i of one advice (Eq. 4-7)."""

    topic: ClassVar[Topic] = Topic.CERTAINTY
    request_id: RequestId
    b_i: Unit
    """Fused certainty b_i, Eq. (6)/(7) (or rt alone without face data)."""
    rt: Unit | None = None
    """Response-time indicator rt, Eq. (4)."""
    f: Unit | None = None
    """Facial-dynamics indicator f, Eq. (5); None without face data."""
    pool: Literal["lop", "iop", "rt_only", "f_only"]
    """How b_i was made: linear / independent opinion pool, or one cue alone."""
    response_time_ms: float | None = Field(default=None, ge=0)
    n_face_frames: Count = 0


class Action(Message):
    """learner -> robot_sim, tablet: the decision for one step with its explanation."""

    topic: ClassVar[Topic] = Topic.ACTION
    request_id: RequestId | None = None
    """The advice request this decision answers, if advice was asked for."""
    episode: Count = 0
    step: Count = 0
    state_id: StateId
    action: ActionId
    source: Source
    advised_action: ActionId | None = None
    rejected: bool = False
    t_h: float | None = None
    """Trust in the human advice t_h(s, a_h), Eq. (10)."""
    t_q: float = 0.0
    """Self-confidence t_q, Eq. (11)."""
    beta: float | None = None
    """Shared-control weight beta, Eq. (12)."""
    p_reject: float | None = None
    """Probability of rejecting the advice, Eq. (14)."""
    b_i: Unit | None = None
    """Certainty used for the advice; 1.0 with ``b_i_source='default'``."""
    b_i_source: Literal["cue_fusion", "default"] | None = None
    """``default`` means no certainty arrived and b_i = 1 was used."""
    advice_timed_out: bool = False

    @model_validator(mode="after")
    def _explanation_consistent(self) -> Action:
        if self.rejected and self.advised_action is None:
            raise ValueError("rejected advice needs advised_action")
        if self.source == "advice" and self.advised_action != self.action:
            raise ValueError("source 'advice' means action == advised_action")
        return self


class Transition(Message):
    """robot_sim -> learner: outcome of executing an action."""

    topic: ClassVar[Topic] = Topic.TRANSITION
    episode: Count
    step: Count
    state_id: StateId
    action: ActionId
    reward: float
    next_state_id: StateId
    done: bool
    """The episode terminated (object dropped)."""
    truncated: bool = False
    """The episode hit the step limit."""
    request_id: RequestId | None = None
    sensed_weight: str | None = None
    """Weight class sensed after GRASP (``HIGH``/``LOW``/...), None otherwise."""


class Episode(Message):
    """robot_sim -> tablet, dashboard, recorder: end of an episode (its return and outcome)."""

    topic: ClassVar[Topic] = Topic.EPISODE
    episode: Count
    return_: float = Field(alias="return")
    """Cumulative reward R_xi of the episode (JSON field ``return``)."""
    steps: Count = 0
    feedback_shown: bool
    """Whether the participant is shown the outcome (protocol's ``feedback_after_episode``)."""
    success: bool | None = None
    object_id: str | None = None
    run: Int64 | None = None


class Trust(Message):
    """learner -> dashboard: the per-state trust table after an episode."""

    topic: ClassVar[Topic] = Topic.TRUST
    episode: Count
    trust: list[float | None]
    """t_h(s, argmax_a H(s, a)) per state; null where no advice was ever given."""
    advised_actions: list[ActionId | None] = Field(default_factory=list)
    """argmax_a H(s, a) per state, null where none."""
    t_q: float = 0.0


CAMERA_FORMAT: Final = 2
"""Version of the camera topic's binary payload (docs/PROTOCOL.md §3 camera). Format 1 was a
JSON object with the image as base64 (``data_b64``); it is refused (``camera_format``)."""
CAMERA_HEADER = struct.Struct(">I")
"""The payload's first 4 bytes: the header's length in bytes, big-endian."""
MAX_CAMERA_HEADER = 4096
"""A longer header is refused: the metadata is a few hundred bytes."""


class CameraFrame(Message):
    """robot_sim -> pages: a camera image of the scene.

    Without ``motion``: the state (episode, step) as the robot entered it, sent before that
    ``state``. With ``motion``: a picture during the action taken in state (episode, step).

    On the wire (camera format 2) the payload is binary: a 4-byte big-endian length, that many
    bytes of UTF-8 JSON (this model's fields, ``image`` excluded), then the encoded image
    itself (:func:`encode_camera`, :func:`split_camera`). The study server hands that payload
    to pages as one binary WebSocket frame, the image untouched."""

    topic: ClassVar[Topic] = Topic.CAMERA
    camera_format: Literal[2] = CAMERA_FORMAT
    """The payload's format (:data:`CAMERA_FORMAT`); another value is refused."""
    episode: Count
    step: Count
    width: int = Field(gt=0, le=INT64_MAX)
    height: int = Field(gt=0, le=INT64_MAX)
    encoding: Literal["png", "jpeg"] = "png"
    motion: bool = False
    """A frame of the robot moving (the action of state (episode, step)), not a state's still."""
    image: bytes = Field(default=b"", exclude=True, repr=False)
    """The encoded image (``encoding``): the payload's bytes after the header, never JSON."""


def encode_camera(frame: CameraFrame) -> bytes:
    """Camera format 2: header length, the JSON header, the image (see :class:`CameraFrame`)."""
    head = frame.__pydantic_serializer__.to_json(frame, by_alias=True)
    return CAMERA_HEADER.pack(len(head)) + head + frame.image


def split_camera(raw: bytes, topic: str = "camera") -> tuple[memoryview, memoryview]:
    """The JSON header and the image of a camera payload, without copying or decoding the
    image; raise :class:`DecodeError` (``camera_format``) for anything else, the old JSON
    message of format 1 included."""
    if raw[:1] == b"{":
        raise DecodeError(DecodeReason.CAMERA_FORMAT,
                          "a JSON camera message (format 1, the image as data_b64) is no longer "
                          f"read: camera format {CAMERA_FORMAT} sends the image as the raw "
                          "payload after a length-prefixed JSON header (docs/PROTOCOL.md §3)",
                          topic)
    view = memoryview(raw)
    if len(view) < CAMERA_HEADER.size:
        raise DecodeError(DecodeReason.CAMERA_FORMAT,
                          f"{len(view)} bytes: shorter than the 4-byte header length", topic)
    (n,) = CAMERA_HEADER.unpack_from(view)
    if n > MAX_CAMERA_HEADER or CAMERA_HEADER.size + n > len(view):
        raise DecodeError(DecodeReason.CAMERA_FORMAT,
                          f"header length {n} in a payload of {len(view)} bytes (at most "
                          f"{MAX_CAMERA_HEADER})", topic)
    end = CAMERA_HEADER.size + n
    return view[CAMERA_HEADER.size:end], view[end:]


class TablesReply(Message):
    """learner's reply to a query on ``lunaa/v1/<session_id>/tables``: Q, H and trust."""

    topic: ClassVar[Topic] = Topic.TABLES
    episode: Count
    q: list[list[float]]
    """Q(s, a), Eq. (1)."""
    h: list[list[float]]
    """Advice module H(s, a), Eq. (9)."""
    trust: list[float | None]
    t_q: float = 0.0
    variant: str | None = None

    @model_validator(mode="after")
    def _shapes(self) -> TablesReply:
        n_actions = {len(row) for row in self.q} | {len(row) for row in self.h}
        if len(n_actions) > 1:
            raise ValueError(f"q and h rows differ in length: {sorted(n_actions)}")
        if not len(self.q) == len(self.h) == len(self.trust):
            raise ValueError(f"q, h, trust have {len(self.q)}, {len(self.h)}, "
                             f"{len(self.trust)} states")
        return self


#: Producer ids: ``<service>.<instance>.<boot>`` (one per process start, see
#: services/common/outbox.py).
ProducerId = ProducerName
#: A per-producer sequence number (1, 2, 3, ... over all sessions of one producer).
ProducerSeq = Annotated[int, Field(ge=1, le=INT64_MAX)]


class Ack(Message):
    """recorder -> the producer it names: these messages of the session are done with.

    Sent after the commit, for every message that carried a producer stamp (the Zenoh
    attachment ``<producer> <seq>``, services/common/outbox.py): stored now, stored already
    (a copy sent again is not stored twice) or refused by the recorder's rules (a session not
    in the database, an ended session); the producer then stops keeping them. Not recorded."""

    topic: ClassVar[Topic] = Topic.ACK
    producer: ProducerId
    seqs: list[ProducerSeq] = Field(min_length=1, max_length=100_000)


#: Why a service held a session: no recorder alive, or too much of it not acknowledged.
HoldReason = Literal["no_recorder", "unacknowledged"]


class Hold(Message):
    """learner, robot_sim -> recorder, dashboard: the service held the session (played nothing
    of it) from ``since_ms`` to ``until_ms``, and why.

    Sent when the hold ends, so that it is recorded by the recorder that came back: while no
    recorder is alive nothing the service sends could be recorded (``no_recorder``), and a
    service also holds a session while more than a few hundred of its messages wait for the
    recorder's acknowledgement (``unacknowledged``: a recorder alive but not committing)."""

    topic: ClassVar[Topic] = Topic.HOLD
    service: str = Field(min_length=1, max_length=64)
    instance: str = Field(min_length=1, max_length=128)
    reason: HoldReason
    since_ms: float
    """Wall clock (epoch ms) when the service held the session."""
    until_ms: float
    """Wall clock (epoch ms) when it let the session go on."""


def _check_options(ids: list[int], names: list[str], ids_name: str, names_name: str) -> None:
    if len(set(ids)) != len(ids):
        raise ValueError(f"{ids_name} has duplicates")
    if names and len(names) != len(ids):
        raise ValueError(f"{names_name} has {len(names)} entries for {len(ids)} {ids_name}")


class Handover(BaseModel):
    """What a learner needs to take up a session at the step its robot waits on (a resume's
    ``Control.handover``): the last recorded ``state`` no action answered, the advice request
    pending for it, and the advice (and its certainty) given while no learner was alive."""

    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)
    state: State
    request: AdviceRequest | None = None
    """The advice request asked for ``state`` and not answered by an action: the learner
    that takes the session up answers this one (same ``request_id``) instead of asking anew."""
    advice: Advice | None = None
    """Advice recorded for ``request`` while no learner was alive to act on it."""
    certainty: Certainty | None = None
    """cue_fusion's certainty of ``advice``, if it was recorded."""

    @model_validator(mode="after")
    def _parts_agree(self) -> Handover:
        s, r = self.state, self.request
        if r is not None and (r.session_id, r.episode, r.step, r.state_id) != (
                s.session_id, s.episode, s.step, s.state_id):
            raise ValueError("the handover's request is not for its state")
        for part in (self.advice, self.certainty):
            if part is None:
                continue
            if r is None or (part.session_id, part.request_id) != (r.session_id, r.request_id):
                raise ValueError("the handover's advice / certainty is not for its request")
        return self


Control.model_rebuild()

#: One topic -> one payload model.
TOPIC_MODELS: dict[Topic, type[Message]] = {
    m.topic: m
    for m in (Control, State, AdviceRequest, Advice, FaceAUs, Certainty, Action, Transition,
              Episode, Trust, CameraFrame, TablesReply, Ack, Hold)
}
assert set(TOPIC_MODELS) == set(Topic)
#: The same table keyed by the topic's str (a Topic is one): no enum look-up per message.
_MODELS_BY_NAME: dict[str, type[Message]] = {t.value: m for t, m in TOPIC_MODELS.items()}


class DecodeReason(StrEnum):
    BAD_KEY = "bad_key"
    UNKNOWN_TOPIC = "unknown_topic"
    NOT_JSON = "not_json"
    NOT_OBJECT = "not_object"
    SCHEMA_VERSION = "schema_version"
    INVALID = "invalid"
    SESSION_MISMATCH = "session_mismatch"
    CAMERA_FORMAT = "camera_format"


class DecodeError(ValueError):
    """A payload that cannot be accepted; ``reason`` is a :class:`DecodeReason`."""

    def __init__(self, reason: DecodeReason, detail: str, topic: str | None = None) -> None:
        self.reason = reason
        self.detail = detail
        self.topic = topic
        super().__init__(f"{reason.value}: {detail}" if topic is None
                         else f"{topic}: {reason.value}: {detail}")


class Rejected(ValueError):
    """A well-formed message that does not fit the receiver's state (stale request, unknown
    session, impossible action); ``reason`` is the key of the reject counter."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


def encode(message: Message) -> bytes:
    """JSON bytes of a message (``return_`` serialised as ``return``); a camera frame's binary
    payload (:func:`encode_camera`)."""
    if isinstance(message, CameraFrame):
        return encode_camera(message)
    # model_dump_json's bytes without its wrapper (about half of the time of a small message)
    # and without the str it makes of them.
    return message.__pydantic_serializer__.to_json(message, by_alias=True)


def as_record(message: Message) -> dict[str, Any]:
    """The message as the JSON-able dict a recorder stores (``model_dump(mode="json",
    by_alias=True)``, without its wrapper)."""
    record: dict[str, Any] = message.__pydantic_serializer__.to_python(
        message, mode="json", by_alias=True)
    return record


def _raw_bytes(payload: Any) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    if isinstance(payload, str):
        return payload.encode()
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if to_bytes is not None:
        return bytes(to_bytes())
    raise DecodeError(DecodeReason.NOT_JSON, f"payload of type {type(payload).__name__}")


def summarise(err: ValidationError, limit: int = 5) -> str:
    """``field.path: message; ...`` for the first ``limit`` errors."""
    parts = []
    for e in err.errors()[:limit]:
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        parts.append(f"{loc}: {_INT64_BOUND if _beyond_64_bits(e) else e['msg']}")
    more = err.error_count() - limit
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


_INT64_BOUND = "an integer does not fit 64 bits"


def _beyond_64_bits(e: Any) -> bool:
    """The error is an integer field's 64-bit bound (:data:`Int64`), not a narrower one."""
    ctx = e.get("ctx") or {}
    return ((e["type"] == "less_than_equal" and ctx.get("le") == INT64_MAX)
            or (e["type"] == "greater_than_equal" and ctx.get("ge") == INT64_MIN))


def model_for(topic: str) -> type[Message]:
    model: type[Message] | None = _MODELS_BY_NAME.get(topic)
    if model is None:
        raise DecodeError(DecodeReason.UNKNOWN_TOPIC, f"unknown topic {topic!r}")
    return model


def decode(topic: str, payload: Any, *, session_id: str | None = None) -> Message:
    """Validate a payload of ``topic``; raise :class:`DecodeError` with a reason.

    With ``session_id`` (the key's session chunk) a payload naming another session is rejected.
    """
    model = model_for(topic)
    raw = payload if type(payload) is bytes else _raw_bytes(payload)
    image = None
    if model is CameraFrame:
        header, image = split_camera(raw, str(topic))
        raw = bytes(header)
    try:
        # model_validate_json without its wrapper (the same call, a tenth of a small decode)
        msg: Message = model.__pydantic_validator__.validate_json(raw, context=_WIRE)
    except ValidationError as err:
        raise _classify(err, str(topic)) from None
    # The fields' integers are bounded by their types; this refuses one beyond 64 bits that
    # would be dropped (an unknown field) or taken as a float. The payload is walked only when
    # its bytes hold 19 digits in a row (a rare case): it is valid JSON by now.
    if raw.translate(_DIGITS).find(_LONG_RUN) >= 0 and _has_huge_int(from_json(raw)):
        raise DecodeError(DecodeReason.INVALID, f"<root>: {_INT64_BOUND}", str(topic))
    if image is not None:
        # The frame is new and no one else holds it: its image is set in place (a frozen model's
        # model_copy would copy the rest again).
        object.__setattr__(msg, "image", bytes(image))
        msg.__pydantic_fields_set__.add("image")
    if session_id is not None and msg.session_id != session_id:
        raise DecodeError(DecodeReason.SESSION_MISMATCH,
                          f"payload session {msg.session_id!r} on key session {session_id!r}",
                          str(topic))
    return msg


def _classify(err: ValidationError, topic: str) -> DecodeError:
    errors = err.errors()
    types = {e["type"] for e in errors}
    if "json_invalid" in types:
        return DecodeError(DecodeReason.NOT_JSON, errors[0]["msg"], topic)
    if any(e["loc"] == () for e in errors) and "model_type" in types:
        return DecodeError(DecodeReason.NOT_OBJECT, "payload is not a JSON object", topic)
    for e in errors:
        if e["type"] == "bad_schema_version":
            return DecodeError(DecodeReason.SCHEMA_VERSION, e["msg"], topic)
        if e["loc"] == ("schema_version",):
            got = e.get("input", "missing")
            return DecodeError(DecodeReason.SCHEMA_VERSION,
                               f"schema_version {got!r}, this service speaks {SCHEMA_VERSION}",
                               topic)
    return DecodeError(DecodeReason.INVALID, summarise(err), topic)


def decode_sample(key: str, payload: Any) -> tuple[SessionKey, Message]:
    """Parse a received key and decode its payload, checking the payload's session."""
    try:
        parsed = parse_key(str(key))
    except InvalidKey as err:
        raise DecodeError(DecodeReason.BAD_KEY, str(err)) from None
    return parsed, decode(parsed.topic, payload, session_id=parsed.session_id)
