"""Zenoh adapter shared by the services: sessions from settings, per-topic QoS, rejects."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from services.common.keys import (
    InvalidKey,
    SessionKey,
    Topic,
    build_ack_key,
    build_key,
    build_liveliness_key,
    build_station_key,
    parse_ack_key,
    parse_key,
)
from services.common.messages import Ack, DecodeError, Message, decode, decode_sample, encode
from services.common.polling import free_port, wait_until
from services.common.settings import DEFAULT_ROUTER_ENDPOINT, ZenohSettings

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
BINARY = zenoh.Encoding.APPLICATION_OCTET_STREAM
"""The camera topic's encoding: its payload is binary (header + image, messages.CameraFrame)."""


def encoding_for(key: str) -> zenoh.Encoding:
    """Zenoh encoding of a session key's payload: binary for ``camera``, else JSON."""
    return BINARY if key.endswith("/" + Topic.CAMERA.value) else JSON


class QoS(NamedTuple):
    """How one topic is sent; see docs/PROTOCOL.md for the reasons."""

    reliable: bool
    """RELIABLE + BLOCK (never lost, the sender waits when a queue is full) or
    BEST_EFFORT + DROP (latest wins)."""
    priority: zenoh.Priority = zenoh.Priority.DATA
    express: bool = False
    """Send at once instead of batching (lower latency for human-paced decisions)."""

    @property
    def congestion_control(self) -> zenoh.CongestionControl:
        return zenoh.CongestionControl.BLOCK if self.reliable else zenoh.CongestionControl.DROP

    @property
    def reliability(self) -> zenoh.Reliability:
        return zenoh.Reliability.RELIABLE if self.reliable else zenoh.Reliability.BEST_EFFORT


_DECISION = QoS(reliable=True, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
_RECORD = QoS(reliable=True, priority=zenoh.Priority.DATA)

#: Per-topic QoS. Everything a decision waits for is reliable + BLOCK (the camera too: the
#: participant decides on its picture); the face stream DROPs.
TOPIC_QOS: dict[Topic, QoS] = {
    Topic.CONTROL: _DECISION,
    Topic.STATE: _DECISION,
    Topic.ADVICE_REQUEST: _DECISION,
    Topic.ADVICE: _DECISION,
    Topic.CERTAINTY: _DECISION,
    Topic.ACTION: _DECISION,
    Topic.TRANSITION: _DECISION,
    Topic.EPISODE: _RECORD,
    Topic.TRUST: _RECORD,
    Topic.TABLES: _RECORD,
    Topic.FACE_AUS: QoS(reliable=False, priority=zenoh.Priority.DATA),
    Topic.CAMERA: QoS(reliable=True, priority=zenoh.Priority.INTERACTIVE_HIGH),
    # the recorder's acknowledgements free the producers' outboxes; a hold is a record
    Topic.ACK: _RECORD,  # below the decisions' lane, batched: see docs/PROTOCOL.md §4
    Topic.HOLD: _RECORD,
}
assert set(TOPIC_QOS) == set(Topic)


# --- sessions ---------------------------------------------------------------------------------
#: Config keys naming files; relative paths in a config file are relative to that file.
_FILE_KEYS = tuple(f"transport/link/tls/{k}" for k in (
    "root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
    "connect_private_key")) + ("transport/auth/usrpwd/dictionary_file",)


def _resolve_files(conf: zenoh.Config, base: Path) -> None:
    """Make the file names of ``_FILE_KEYS`` absolute against ``base`` (Zenoh itself would
    take them from the working directory), so a ``lunaa secure init`` directory works from
    wherever it is copied."""
    for key in _FILE_KEYS:
        value = json.loads(conf.get_json(key))
        if isinstance(value, str) and value and not Path(value).is_absolute():
            conf.insert_json5(key, json.dumps(str(base / value)))


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` from settings (``config_file`` first, then the fields on top).

    The file's own connect endpoints win over the *default* one (``lunaa up``'s router on
    loopback), so ``--zenoh-config learner.json5`` alone reaches the router that file names;
    an explicit ``--connect`` (or ``LUNAA__ZENOH__CONNECT``) other than that default wins
    over the file."""
    conf = (zenoh.Config.from_file(str(settings.config_file)) if settings.config_file
            else zenoh.Config())
    if settings.config_file:
        _resolve_files(conf, Path(settings.config_file).resolve().parent)
    conf.insert_json5("mode", json.dumps(settings.mode))
    file_connects = bool(settings.config_file) and bool(json.loads(
        conf.get_json("connect/endpoints")))
    if settings.connect and not (file_connects
                                 and settings.connect == [DEFAULT_ROUTER_ENDPOINT]):
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(settings.gossip_scouting))
    if settings.connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(settings.connect_timeout_ms))
    if settings.exit_on_failure is not None:
        conf.insert_json5("connect/exit_on_failure", json.dumps(settings.exit_on_failure))
    return conf


def open_session(settings: ZenohSettings | None = None) -> zenoh.Session:
    """Open a Zenoh session; use as ``with open_session(s) as session: ...``.

    A client cannot open while its router is down, so opening is retried for
    ``settings.open_timeout_s`` (services may start before the router); the last error is
    raised after that. Once open, Zenoh reconnects by itself when the router restarts.
    """
    settings = settings or ZenohSettings()
    deadline = time.monotonic() + settings.open_timeout_s
    delay = 0.1
    while True:
        try:
            return zenoh.open(zenoh_config(settings))
        except zenoh.ZError as err:
            if time.monotonic() + delay > deadline:
                raise ConnectionError(f"cannot open a zenoh {settings.mode} session connecting to "
                                      f"{settings.connect or 'nothing'}: {err}") from err
            log.info("zenoh not reachable yet (%s), retrying in %.1f s", err, delay)
            time.sleep(delay)
            delay = min(delay * 2, 2.0)


def open_router(listen: str | Iterable[str] = "tcp/127.0.0.1:7447", *,
                multicast_scouting: bool = False,
                config_file: str | Path | None = None) -> zenoh.Session:
    """An embedded Zenoh router (the Python binding in router mode) listening on ``listen``;
    ``config_file`` (e.g. ``router.json5`` of ``lunaa secure init``: TLS, usrpwd, access
    control) is loaded first."""
    endpoints = [listen] if isinstance(listen, str) else list(listen)
    return open_session(ZenohSettings(mode="router", connect=[], listen=endpoints,
                                      multicast_scouting=multicast_scouting, open_timeout_s=0,
                                      config_file=None if config_file is None
                                      else Path(config_file)))


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (for tests)."""
    return f"tcp/{host}:{free_port(host)}"


# --- publishing -------------------------------------------------------------------------------
def qos_for(key: str, reliable: bool | None = None) -> QoS:
    """The topic's QoS, or ``reliable`` forced on / off."""
    qos = TOPIC_QOS[parse_key(key).topic]
    if reliable is None or reliable == qos.reliable:
        return qos
    return QoS(reliable=reliable, priority=qos.priority, express=qos.express)


def message_key(message: Message) -> str:
    """The key a message is sent on: ``lunaa/v1/<session>/<topic>``, an ack's
    ``lunaa/v1/<session>/ack/<producer>`` (docs/PROTOCOL.md §1)."""
    if isinstance(message, Ack):
        return build_ack_key(message.session_id, message.producer)
    return build_key(message.session_id, message.topic)


def _check(key: str, message: Message) -> None:
    sk = parse_key(key)
    if sk.topic != message.topic or sk.session_id != message.session_id or (
            isinstance(message, Ack) and parse_ack_key(key).producer != message.producer):
        raise ValueError(f"{type(message).__name__} of session {message.session_id!r} "
                         f"does not belong on {key!r}")


def publish(session: zenoh.Session, key: str, message: Message, *,
            reliable: bool | None = None) -> None:
    """Put ``message`` on ``key`` with the topic's QoS (``reliable`` overrides it)."""
    _check(key, message)
    qos = qos_for(key, reliable)
    session.put(key, encode(message), encoding=encoding_for(key),
                congestion_control=qos.congestion_control, priority=qos.priority,
                express=qos.express)


def send(session: zenoh.Session, message: Message, *, reliable: bool | None = None) -> None:
    """Publish on the message's own key (:func:`message_key`)."""
    publish(session, message_key(message), message, reliable=reliable)


def declare_publisher(session: zenoh.Session, key: str, reliable: bool | None = None,
                      express: bool | None = None) -> zenoh.Publisher:
    """A publisher with the topic's QoS, reliability included (for hot paths); ``express``
    overrides the topic's (None keeps it)."""
    qos = qos_for(key, reliable)
    return session.declare_publisher(
        key, encoding=encoding_for(key), congestion_control=qos.congestion_control,
        priority=qos.priority,
        express=qos.express if express is None else express, reliability=qos.reliability)


class Publishers:
    """Declared publishers cached per key: ``pubs.send(message)`` on a hot path."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._pubs: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._of_session: dict[str, list[tuple[str, bool]]] = {}
        self._lock = threading.Lock()
        self.declared = 0
        """Publishers declared so far (each a fresh key's cost)."""
        self._later: deque[tuple[str, str, bool]] = deque()
        """(session, key, batch) to declare at :meth:`declare_prepared` (:meth:`prepare_later`)."""

    def send(self, message: Message, *, batch: bool = False,
             attachment: bytes | None = None) -> None:
        """Put ``message`` with its topic's QoS; ``batch=True`` lets Zenoh batch it even on an
        express topic (a sender with more messages queued: the last one, sent express, flushes
        the batch, and within one priority Zenoh keeps the order). ``attachment``: Zenoh's
        attachment of the sample (the outbox's producer stamp)."""
        key = message_key(message)
        pub = self._pubs.get((key, batch))
        if pub is None:
            pub = self._declare(message.session_id, key, batch)
        if attachment is None:
            pub.put(encode(message))
        else:
            pub.put(encode(message), attachment=attachment)

    def _declare(self, session_id: str, key: str, batch: bool) -> zenoh.Publisher:
        cache = (key, batch)
        with self._lock:
            pub = self._pubs.get(cache)
            if pub is None:
                pub = self._pubs[cache] = declare_publisher(
                    self.session, key, express=False if batch else None)
                self._of_session.setdefault(session_id, []).append(cache)
                self.declared += 1
            return pub

    def prepare(self, session_id: str, topics: Iterable[str], *, batch: bool = False) -> None:
        """Declare now the publishers :meth:`send` will use for the session's ``topics``
        (``batch`` as it will send them), instead of at its first message of each: a service
        calls it at a session's start, after what the start sends, so that the session's first
        round, which for many sessions started at once comes all at the same time, does not
        pay for the declares. Declaring a fresh key costs a Zenoh client more the more keys it
        used before (bench/bench_zenoh_keys.py): 0.1-0.4 ms of CPU each, and the GIL taken
        again after it. :meth:`forget` undeclares them with the others."""
        for topic in topics:
            key = build_key(session_id, topic)
            if (key, batch) not in self._pubs:
                self._declare(session_id, key, batch)

    def prepare_later(self, session_id: str, topics: Iterable[str], *,
                      batch: bool = False) -> None:
        """:meth:`prepare`, but declared by the next :meth:`declare_prepared`: a service's
        worker calls it once the input queued is handled (and its deadline thread at every
        wake), so that 200 starts queued at once are all handled first and their declares
        come after, not one between each start and the next."""
        with self._lock:
            self._later.extend((session_id, build_key(session_id, t), batch) for t in topics)

    def declare_prepared(self) -> int:
        """Declare what :meth:`prepare_later` queued (not a forgotten session's, not a key
        declared meanwhile); return how many were declared."""
        n = 0
        while self._later:
            with self._lock:  # taken and declared under the lock: no forget() in between
                if not self._later:
                    break
                sid, key, batch = self._later.popleft()
                if (key, batch) in self._pubs:
                    continue
                self._pubs[key, batch] = declare_publisher(
                    self.session, key, express=False if batch else None)
                self._of_session.setdefault(sid, []).append((key, batch))
                self.declared += 1
                n += 1
        return n

    def forget(self, session_id: str) -> None:
        """Undeclare the publishers of a finished session (and forget what was prepared of it
        and not declared yet)."""
        with self._lock:
            if any(sid == session_id for sid, _, _ in self._later):
                self._later = deque(x for x in self._later if x[0] != session_id)
            for cache in self._of_session.pop(session_id, ()):
                self._pubs.pop(cache).undeclare()


# --- rejects and subscribing ------------------------------------------------------------------
class RejectCounter:
    """Counts malformed or unwanted messages per reason and logs them (rate-limited).

    The first ``log_first`` rejects of each reason are logged, then every ``log_every``-th, so a
    flood of garbage cannot flood the log. Thread-safe: Zenoh callbacks run on Zenoh's threads.
    """

    def __init__(self, service: str, *, logger: logging.Logger | None = None,
                 log_first: int = 10, log_every: int = 1000) -> None:
        self.service = service
        self.log = logger or logging.getLogger(f"services.{service}")
        self.log_first = log_first
        self.log_every = log_every
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def reject(self, reason: str, detail: str = "", key: str | None = None) -> None:
        with self._lock:
            self._counts[reason] += 1
            n = self._counts[reason]
        if n <= self.log_first or n % self.log_every == 0:
            where = f" on {key}" if key else ""
            self.log.warning("%s rejected a message%s: %s: %s (%d so far)", self.service, where,
                             reason, detail[:300], n)

    def reject_error(self, err: DecodeError, key: str | None = None) -> None:
        self.reject(str(err.reason), err.detail, key)

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts[reason]

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


Handler = Callable[[SessionKey, Message], None]


def subscribe(session: zenoh.Session, key_expr: str, handler: Handler,
              rejects: RejectCounter, *, direct: bool = False) -> zenoh.Subscriber[None]:
    """Subscribe to ``key_expr``; ``handler(session_key, message)`` gets only valid messages.

    Undecodable payloads are counted in ``rejects``; an exception in the handler is logged and
    counted as ``handler_error`` instead of killing Zenoh's callback thread.

    zenoh-python runs each subscriber's callback on a Python thread of its own, so two
    subscribers of one session may see their samples in either order. ``direct=True`` runs the
    handler on Zenoh's receiving thread instead: the direct subscribers of a session then see
    samples in arrival order (what one publisher sent in one priority stays in order). The
    handler must then be quick and never block (e.g. hand over to an event loop).
    """

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            sk, msg = decode_sample(key, sample.payload)
        except DecodeError as err:
            rejects.reject_error(err, key)
            return
        try:
            handler(sk, msg)
        except Exception as exc:  # noqa: BLE001 - a service must survive a bad message
            rejects.log.exception("handler failed on %s", key)
            rejects.reject("handler_error", repr(exc), key)

    if direct:
        return session.declare_subscriber(key_expr,
                                          zenoh.handlers.Callback(on_sample, indirect=False))
    return session.declare_subscriber(key_expr, on_sample)


# --- liveliness and queries -------------------------------------------------------------------
def declare_token(session: zenoh.Session, service: str, instance: str) -> zenoh.LivelinessToken:
    """Announce ``lunaa/v1/services/<service>/<instance>`` while the session lives."""
    return session.liveliness().declare_token(build_liveliness_key(service, instance))


def declare_tokens(session: zenoh.Session, service: str, instance: str,
                   station: str | None = None) -> list[zenoh.LivelinessToken]:
    """The service token, and with a ``station`` also
    ``lunaa/v1/stations/<station>/<service>/<instance>`` (which booth the instance serves)."""
    tokens = [declare_token(session, service, instance)]
    if station is not None:
        tokens.append(session.liveliness().declare_token(
            build_station_key(station, service, instance)))
    return tokens


def _matching(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub``: zenoh-python 1.x's ``matching_status`` is a
    ``MatchingStatus`` (its ``.matching``), which its type stub calls a bool."""
    status: Any = pub.matching_status
    return bool(status.matching)


def wait_matched(session: zenoh.Session, key: str, timeout_s: float = 10.0) -> None:
    """Wait until a subscriber matches ``key`` (through the router, for a client), so that a
    put on ``key`` from ``session`` now reaches it. A subscriber of ``session`` itself matches
    at once: to wait for one's own subscription to be routed, probe from another session."""
    pub = session.declare_publisher(key)
    try:
        wait_until(lambda: _matching(pub), timeout_s, f"a subscriber of {key}",
                   error=TimeoutError)
    finally:
        pub.undeclare()


def alive(session: zenoh.Session, key_expr: str, timeout_s: float = 2.0) -> list[str]:
    """Keys of the liveliness tokens currently matching ``key_expr``."""
    out = []
    for reply in session.liveliness().get(key_expr, timeout=timeout_s):
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr))
    return sorted(out)


def answer(query: zenoh.Query, message: Message) -> None:
    """Reply to a query with a message on the message's own key."""
    # QoS of a reply follows the query's (Zenoh >= 1.x ignores per-reply settings).
    query.reply(message_key(message), encode(message), encoding=JSON)


def query(session: zenoh.Session, selector: str, *, timeout_s: float = 2.0,
          rejects: RejectCounter | None = None, payload: Any = None) -> list[Message]:
    """All valid replies to a query (e.g. ``lunaa/v1/<s>/tables``); bad ones go to ``rejects``."""
    out: list[Message] = []
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
    for reply in session.get(selector, **kwargs):
        sample = reply.ok
        if sample is None:
            if rejects is not None:
                err = reply.err
                rejects.reject("reply_error", str(err.payload.to_string()) if err else "")
            continue
        key = str(sample.key_expr)
        try:
            out.append(decode_sample(key, sample.payload)[1])
        except DecodeError as err:
            if rejects is not None:
                rejects.reject_error(err, key)
    return out


def declare_queryable(session: zenoh.Session, key_expr: str,
                      handler: Callable[[zenoh.Query], None],
                      rejects: RejectCounter) -> zenoh.Queryable[None]:
    """A queryable whose handler errors are logged and counted, not raised into Zenoh.

    A query on a key that is no session key (``lunaa/v1/services/tables``, a bad session id)
    is refused as ``bad_key``: counted, logged, answered with an error reply."""

    def on_query(q: zenoh.Query) -> None:
        try:
            handler(q)
        except InvalidKey as err:
            rejects.reject("bad_key", str(err), str(q.key_expr))
            q.reply_err(f"bad_key: {err}".encode())
        except Exception as exc:  # noqa: BLE001 - a service must survive a bad query
            rejects.log.exception("query handler failed on %s", q.key_expr)
            rejects.reject("handler_error", repr(exc), str(q.key_expr))

    return session.declare_queryable(key_expr, on_query)


def decode_query_key(q: zenoh.Query) -> SessionKey:
    """The session and topic a query names (raises ``InvalidKey`` for wildcards)."""
    return parse_key(str(q.key_expr))


__all__ = [
    "JSON", "QoS", "TOPIC_QOS", "Publishers", "RejectCounter", "alive", "answer",
    "declare_publisher", "declare_queryable", "declare_token", "decode", "decode_query_key",
    "free_tcp_endpoint", "message_key", "open_router", "open_session", "publish", "qos_for",
    "query", "send", "subscribe", "wait_matched", "zenoh_config",
]
