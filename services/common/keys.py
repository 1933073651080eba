"""Zenoh key-expression layout of LUNAA: format constants and pure build_*/parse_* functions."""

from __future__ import annotations

import re
import uuid
from enum import StrEnum
from functools import lru_cache
from typing import NamedTuple
from urllib.parse import quote, unquote

from services.common.ids import MAX_ID_LENGTH as MAX_ID_LENGTH  # re-exported
from services.common.ids import MAX_PRODUCER_LENGTH, NAME_PATTERN, SESSION_ID_PATTERN

PREFIX = "lunaa"
VERSION = "v1"
ROOT = f"{PREFIX}/{VERSION}"
#: Per-session data: ``lunaa/v1/<session_id>/<topic>``.
SESSION_KEY_FORMAT = ROOT + "/{session_id}/{topic}"
#: Acknowledgements, one key per producer: ``lunaa/v1/<session_id>/ack/<producer>`` (since
#: 2026-12-24, docs/PROTOCOL.md §6). Five chunks, so ``lunaa/v1/*/*`` (the learner's channel,
#: the recorder) does not match them, and each producer subscribes to its own acks only.
ACK_KEY_FORMAT = ROOT + "/{session_id}/ack/{producer}"
#: Who stamps a message (services/common/outbox.py): ``<service>.<instance>.<boot>``, the boot
#: new at every process start. It is the ack key's last chunk.
PRODUCER_FORMAT = "{service}.{instance}.{boot}"
#: Liveliness tokens: ``lunaa/v1/services/<service>/<instance>``.
SERVICES_CHUNK = "services"
LIVELINESS_KEY_FORMAT = ROOT + "/" + SERVICES_CHUNK + "/{service}/{instance}"
#: Station tokens: ``lunaa/v1/stations/<station>/<service>/<instance>`` (the booth an instance
#: serves; declared beside its service token).
STATIONS_CHUNK = "stations"
STATION_KEY_FORMAT = ROOT + "/" + STATIONS_CHUNK + "/{station}/{service}/{instance}"
#: Re-sent messages, for the recorder only: ``lunaa/v1/resend/<session_id>/<topic>`` (a producer
#: sends what no recorder acknowledged again when one is back; services/common/outbox.py). Five
#: chunks, so no ``lunaa/v1/*/*`` subscriber (a service, a page) takes a copy as new input.
RESEND_CHUNK = "resend"
RESEND_KEY_FORMAT = ROOT + "/" + RESEND_CHUNK + "/{session_id}/{topic}"

#: The session ids ``lunaa play`` publishes into start with this (``play-3f9c...``): replays
#: of recorded sessions, which the services and the recorder ignore and the dashboard shows.
PLAY_PREFIX = "play-"
#: A running play's token: ``lunaa/v1/plays/<play session>/<protocol>/<recorded session>``
#: (declared by ``lunaa play`` while it plays; the study server lists the plays from them).
PLAYS_CHUNK = "plays"
PLAY_KEY_FORMAT = ROOT + "/" + PLAYS_CHUNK + "/{play}/{protocol}/{source}"

#: One key chunk we produce: unreserved URL characters and %XX escapes (never / * $ # ? @ ~).
_CHUNK = re.compile(SESSION_ID_PATTERN)
_PRODUCER = re.compile(NAME_PATTERN)
#: Chunks that may not be session ids because they would collide with other key families.
RESERVED_SESSION_IDS = frozenset({SERVICES_CHUNK, STATIONS_CHUNK, RESEND_CHUNK, PLAYS_CHUNK})


class Topic(StrEnum):
    """Every topic under ``lunaa/v1/<session_id>/``; ``tables`` is queried, not published."""

    CONTROL = "control"
    STATE = "state"
    ADVICE_REQUEST = "advice_request"
    ADVICE = "advice"
    FACE_AUS = "face_aus"
    CERTAINTY = "certainty"
    ACTION = "action"
    TRANSITION = "transition"
    EPISODE = "episode"
    TRUST = "trust"
    CAMERA = "camera"
    TABLES = "tables"
    ACK = "ack"
    HOLD = "hold"


TOPICS: tuple[str, ...] = tuple(t.value for t in Topic)


#: Ids and keys repeat (one per session and topic), so checking, building and parsing them is
#: cached: on a service's hot path the checks would otherwise run for every message. Bad input
#: raises, and an exception is never cached. The bound keeps a flood of distinct keys from
#: growing memory.
_KEY_CACHE = 16_384


class InvalidKey(ValueError):
    """A key or id that does not follow the layout; the message says which part and why."""


class SessionKey(NamedTuple):
    session_id: str
    topic: Topic


class AckKey(NamedTuple):
    session_id: str
    producer: str


class ServiceToken(NamedTuple):
    service: str
    instance: str


class StationToken(NamedTuple):
    station: str
    service: str
    instance: str


def _check_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise InvalidKey(f"{what} must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LENGTH:
        raise InvalidKey(f"{what} longer than {MAX_ID_LENGTH} characters: {value[:20]!r}...")
    if not _CHUNK.match(value):
        raise InvalidKey(
            f"{what} {value!r} may only hold letters, digits, '_', '.', '-' and %XX escapes "
            "(use encode_session_id() for arbitrary text)"
        )
    return value


def validate_session_id(session_id: str) -> str:
    """Return ``session_id`` if it is one safe key chunk, else raise :class:`InvalidKey`."""
    if type(session_id) is str:  # every message's id is checked: remember the valid ones
        return _valid_session_id(session_id)
    return _valid_session_id.__wrapped__(session_id)  # not a plain str: check, do not cache


@lru_cache(maxsize=_KEY_CACHE)
def _valid_session_id(session_id: str) -> str:
    _check_chunk(session_id, "session id")
    if session_id in RESERVED_SESSION_IDS:
        raise InvalidKey(f"session id {session_id!r} is reserved")
    return session_id


def is_valid_session_id(session_id: object) -> bool:
    try:
        validate_session_id(session_id)  # type: ignore[arg-type]
    except InvalidKey:
        return False
    return True


def encode_session_id(raw: str) -> str:
    """Percent-encode arbitrary text (e.g. ``lab/2024 P07``) into a valid session id."""
    if not raw:
        raise InvalidKey("session id must be a non-empty string")
    encoded = quote(raw, safe="").replace("~", "%7E")
    if encoded in RESERVED_SESSION_IDS:
        encoded = encoded.replace("s", "%73", 1)
    return validate_session_id(encoded)


def decode_session_id(session_id: str) -> str:
    """Inverse of :func:`encode_session_id`."""
    return unquote(validate_session_id(session_id))


def new_session_id(prefix: str = "s") -> str:
    """A fresh random session id, e.g. ``s-3f9c0a1b2d4e``."""
    return validate_session_id(f"{prefix}-{uuid.uuid4().hex[:12]}")


def validate_name(name: str, what: str = "name") -> str:
    """Service and instance names follow the same chunk rule as session ids."""
    return _check_chunk(name, what)


def _topic(topic: str) -> Topic:
    try:
        return Topic(topic)
    except ValueError:
        raise InvalidKey(f"unknown topic {topic!r}; known: {', '.join(TOPICS)}") from None


@lru_cache(maxsize=_KEY_CACHE)
def build_key(session_id: str, topic: str) -> str:
    """``lunaa/v1/<session_id>/<topic>``; an ack's key names its producer
    (:func:`build_ack_key`)."""
    t = _topic(topic)
    if t is Topic.ACK:
        raise InvalidKey("an ack's key names its producer: build_ack_key(session_id, producer)")
    return SESSION_KEY_FORMAT.format(session_id=validate_session_id(session_id), topic=t.value)


def validate_producer(producer: str) -> str:
    """Return ``producer`` if it can be a producer id (and so an ack key's last chunk)."""
    if not isinstance(producer, str) or not producer or len(producer) > MAX_PRODUCER_LENGTH \
            or not _PRODUCER.match(producer):
        raise InvalidKey(f"producer {producer!r} is not 1-{MAX_PRODUCER_LENGTH} letters, "
                         "digits, '_', '.', '-'")
    return producer


def build_producer_id(service: str, instance: str, boot: str) -> str:
    """A producer id, :data:`PRODUCER_FORMAT`."""
    return validate_producer(PRODUCER_FORMAT.format(
        service=validate_name(service, "service"), instance=validate_name(instance, "instance"),
        boot=validate_name(boot, "boot")))


@lru_cache(maxsize=_KEY_CACHE)
def build_ack_key(session_id: str, producer: str) -> str:
    """``lunaa/v1/<session_id>/ack/<producer>``: the recorder's acks of one producer."""
    return ACK_KEY_FORMAT.format(session_id=validate_session_id(session_id),
                                 producer=validate_producer(producer))


def parse_key(key: str) -> SessionKey:
    """Split ``lunaa/v1/<session_id>/<topic>`` (an ack's ``lunaa/v1/<session_id>/ack/<producer>``);
    raise :class:`InvalidKey` naming the bad part."""
    return _parse_key(str(key))


#: Why a key of before a contract change of v1 is refused (docs/PROTOCOL.md §6).
_MOVED = {Topic.ACK.value: f"acks name their producer since 2026-12-24: {ACK_KEY_FORMAT}"}


@lru_cache(maxsize=_KEY_CACHE)
def _parse_key(key: str) -> SessionKey:
    parts = key.split("/")
    if len(parts) == 5 and parts[3] == Topic.ACK.value and parts[0] == PREFIX:
        if parts[1] != VERSION:
            raise InvalidKey(f"key {key!r} has version {parts[1]!r}, expected {VERSION!r}")
        validate_producer(parts[4])
        return SessionKey(validate_session_id(parts[2]), Topic.ACK)
    if len(parts) != 4 or parts[0] != PREFIX:
        raise InvalidKey(f"key {key!r} is not of the form {SESSION_KEY_FORMAT}")
    if parts[1] != VERSION:
        raise InvalidKey(f"key {key!r} has version {parts[1]!r}, expected {VERSION!r}")
    moved = _MOVED.get(parts[3])
    if moved is not None:
        raise InvalidKey(f"key {key!r} is of an older contract: {moved}")
    return SessionKey(validate_session_id(parts[2]), _topic(parts[3]))


def parse_ack_key(key: str) -> AckKey:
    """The session and producer of an ack key (raises :class:`InvalidKey`)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[3] != Topic.ACK.value:
        raise InvalidKey(f"key {key!r} is not of the form {ACK_KEY_FORMAT}")
    sk = parse_key(key)
    return AckKey(sk.session_id, parts[4])


def build_resend_key(session_id: str, topic: str) -> str:
    """``lunaa/v1/resend/<session_id>/<topic>``: a message sent again for the recorder."""
    return RESEND_KEY_FORMAT.format(session_id=validate_session_id(session_id),
                                    topic=_topic(topic).value)


def resend_key_expr(key_expr: str) -> str:
    """The resend twin of a session key expression (``lunaa/v1/*/*`` ->
    ``lunaa/v1/resend/*/*``)."""
    rest = key_expr.removeprefix(ROOT + "/")
    return f"{ROOT}/{RESEND_CHUNK}/{rest}"


def parse_resend_key(key: str) -> SessionKey:
    """The session key a resend key stands for (raises :class:`InvalidKey`)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[:3] != [PREFIX, VERSION, RESEND_CHUNK]:
        raise InvalidKey(f"key {key!r} is not of the form {RESEND_KEY_FORMAT}")
    return parse_key("/".join([PREFIX, VERSION, *parts[3:]]))


def build_tables_key(session_id: str) -> str:
    """Query key of a session's learner tables (Q, H, trust): ``lunaa/v1/<session_id>/tables``."""
    return build_key(session_id, Topic.TABLES)


def build_liveliness_key(service: str, instance: str) -> str:
    """``lunaa/v1/services/<service>/<instance>``."""
    return LIVELINESS_KEY_FORMAT.format(service=validate_name(service, "service"),
                                        instance=validate_name(instance, "instance"))


def parse_liveliness_key(key: str) -> ServiceToken:
    parts = str(key).split("/")
    if len(parts) != 5 or parts[:3] != [PREFIX, VERSION, SERVICES_CHUNK]:
        raise InvalidKey(f"key {key!r} is not of the form {LIVELINESS_KEY_FORMAT}")
    return ServiceToken(validate_name(parts[3], "service"), validate_name(parts[4], "instance"))


def build_station_key(station: str, service: str, instance: str) -> str:
    """``lunaa/v1/stations/<station>/<service>/<instance>``."""
    return STATION_KEY_FORMAT.format(station=validate_name(station, "station"),
                                     service=validate_name(service, "service"),
                                     instance=validate_name(instance, "instance"))


def parse_station_key(key: str) -> StationToken:
    parts = str(key).split("/")
    if len(parts) != 6 or parts[:3] != [PREFIX, VERSION, STATIONS_CHUNK]:
        raise InvalidKey(f"key {key!r} is not of the form {STATION_KEY_FORMAT}")
    return StationToken(validate_name(parts[3], "station"), validate_name(parts[4], "service"),
                        validate_name(parts[5], "instance"))


def station_wildcard(station: str | None = None) -> str:
    """The station tokens of every station, or of one."""
    st = "*" if station is None else validate_name(station, "station")
    return f"{ROOT}/{STATIONS_CHUNK}/{st}/*/*"


def is_play(session_id: str) -> bool:
    """Whether ``session_id`` is a play's (``lunaa play``), which no service serves."""
    return session_id.startswith(PLAY_PREFIX)


#: Every key of a play's session: ``lunaa/v1/play-$*/<topic>`` (``$*``: within the chunk).
PLAY_SESSIONS_WILDCARD = f"{ROOT}/{PLAY_PREFIX}$*/*"
#: The start of every key of a play's session, to skip them by key before decoding.
PLAY_KEY_START = f"{ROOT}/{PLAY_PREFIX}"


class PlayToken(NamedTuple):
    play: str
    protocol: str
    source: str


def build_play_key(play: str, protocol: str, source: str) -> str:
    """The liveliness key a running play declares (:data:`PLAY_KEY_FORMAT`)."""
    return PLAY_KEY_FORMAT.format(play=validate_session_id(play),
                                  protocol=encode_session_id(protocol),
                                  source=encode_session_id(source))


def parse_play_key(key: str) -> PlayToken:
    """Inverse of :func:`build_play_key`; :class:`InvalidKey` for anything else."""
    parts = key.split("/")
    if len(parts) != 6 or "/".join(parts[:3]) != f"{ROOT}/{PLAYS_CHUNK}":
        raise InvalidKey(f"not a play token: {key!r}")
    play = validate_session_id(parts[3])
    if not is_play(play):
        raise InvalidKey(f"play token of a session that is not a play's: {key!r}")
    return PlayToken(play, decode_session_id(parts[4]), decode_session_id(parts[5]))


def plays_wildcard() -> str:
    """Every running play's token."""
    return f"{ROOT}/{PLAYS_CHUNK}/*/*/*"


def liveliness_wildcard(service: str | None = None) -> str:
    """All service tokens, or all instances of one service."""
    svc = "*" if service is None else validate_name(service, "service")
    return f"{ROOT}/{SERVICES_CHUNK}/{svc}/*"


def topic_wildcard(topic: str, *, session: str = "*") -> str:
    """One topic of every session, e.g. ``lunaa/v1/*/advice`` (``lunaa/v1/*/ack/*``: the acks
    of every producer); ``session`` another chunk pattern (``play-$*``: every play's)."""
    t = _topic(topic)
    tail = f"{t.value}/*" if t is Topic.ACK else t.value
    return f"{ROOT}/{session}/{tail}"


def ack_wildcard(producer: str | None = None) -> str:
    """The acks of one producer in every session (what its outbox subscribes to), or of all."""
    return f"{ROOT}/*/{Topic.ACK.value}/{'*' if producer is None else validate_producer(producer)}"


def service_acks_wildcard(service: str) -> str:
    """The acks of every producer of one service, whatever its instance and boot
    (``lunaa/v1/*/ack/learner.$*``): what the secure stack lets that service subscribe to."""
    return f"{ROOT}/*/{Topic.ACK.value}/{validate_name(service, 'service')}.$*"


def session_wildcard(session_id: str) -> str:
    """Everything of one session: ``lunaa/v1/<session_id>/**``."""
    return f"{ROOT}/{validate_session_id(session_id)}/**"


#: Every per-session topic of every session (does not match liveliness tokens: 5 chunks).
ALL_SESSIONS_WILDCARD = f"{ROOT}/*/*"
#: Every resent message of every session (the recorder's second subscription).
ALL_RESENDS_WILDCARD = f"{ROOT}/{RESEND_CHUNK}/*/*"
#: ``advice`` and ``advice_request`` of every session and nothing else (``$*`` matches within
#: a chunk: ``advice`` followed by anything).
ADVICE_TOPICS_WILDCARD = f"{ROOT}/*/{Topic.ADVICE.value}$*"
