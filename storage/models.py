"""SQLAlchemy 2 typed models of a study: studies, participants, sessions, the event log and the
replay results beside the sessions they came from."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    func,
    select,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, column_property, mapped_column, relationship

#: Session status values; ``stopped`` and ``finished`` are final.
STATUSES = ("created", "running", "paused", "stopped", "finished")
FINAL_STATUSES = frozenset({"stopped", "finished"})
#: Statuses of a session not yet over (``stop`` is allowed in each).
OPEN_STATUSES = tuple(s for s in STATUSES if s not in FINAL_STATUSES)
#: Experimenter command -> (the statuses it may be given in, the status it leads to). The one
#: copy of the rule: the REST control route, the tablet view and the pages (sent to them) use it.
COMMANDS: dict[str, tuple[tuple[str, ...], str]] = {
    "start": (("created",), "running"),
    "pause": (("running",), "paused"),
    "resume": (("paused",), "running"),
    "stop": (OPEN_STATUSES, "stopped"),
}
#: A study visit's status (docs/STUDY_SERVER.md "Studies"): enrolled -> in_progress -> completed;
#: refused, abandoned and withdrawn end it early and free its slot.
VISIT_STATUSES = ("enrolled", "in_progress", "completed", "refused", "abandoned", "withdrawn")
VISIT_FINAL = frozenset({"completed", "refused", "abandoned", "withdrawn"})
VISIT_ENDED_EARLY = frozenset({"refused", "abandoned", "withdrawn"})
"""Final, not completed: the visit's slot is freed (an ``assignments`` row says so)."""
VISIT_ACTIVE = ("enrolled", "in_progress")
#: What an ``assignments`` audit row records.
ASSIGNMENT_EVENTS = ("assigned", "reassigned", "freed")
#: Who a participant is: a person (``real``) or one of ``lunaa simulate``'s (``simulated``).
PARTICIPANT_KINDS = ("real", "simulated")
#: Statuses in which a session holds its station (one such session per station).
ACTIVE_STATUSES = ("running", "paused")
#: A participant's pseudonymous code (no names needed, none wanted).
CODE_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
JOIN_CODE_LENGTH = 8

#: Constraint names fixed so migrations can refer to them on every backend.
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


_ACTIVE_WHERE = ("station IS NOT NULL AND status IN ("
                 + ", ".join(f"'{s}'" for s in ACTIVE_STATUSES) + ")")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite keeps no zone; we add it back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: pass an aware (UTC) datetime")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Study(Base):
    """A study (a study file, services/studies) as enrolled: the file text it was last enrolled
    with, and the counter every assignment bumps (the row an enrolment locks)."""

    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    version: Mapped[str | None] = mapped_column(String(64), default=None)
    """The study file's ``version`` at the last enrolment."""
    sha256: Mapped[str | None] = mapped_column(String(64), default=None)
    """SHA-256 of ``source``."""
    source: Mapped[str | None] = mapped_column(Text, default=None)
    """The study file's text at the last enrolment (the data package records it)."""
    assignment_seq: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Bumped by every assignment in the same transaction: the UPDATE that serialises
    enrolments (SQLite's write lock, PostgreSQL's row lock), storage.repo.enrol_visit."""


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (
        CheckConstraint("kind IN (" + ", ".join(f"'{k}'" for k in PARTICIPANT_KINDS) + ")",
                        name="kind"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id"), default=None)
    code: Mapped[str] = mapped_column(String(32), unique=True)
    """Pseudonymous code, 1-32 characters of ``[A-Za-z0-9_-]``."""
    kind: Mapped[str] = mapped_column(String(16), default="real", server_default="real")
    """``real`` (a person) or ``simulated`` (``lunaa simulate``); offline jobs filter on it."""
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    sessions: Mapped[list[StudySession]] = relationship(back_populates="participant",
                                                        order_by="StudySession.created_at")


class StudySession(Base):
    """One run of a protocol with one participant; its id is the Zenoh key's session chunk."""

    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint("status IN (" + ", ".join(f"'{s}'" for s in STATUSES) + ")",
                        name="status"),
        # one running or paused session per station, decided by the database (two starts at
        # once on one station: the second UPDATE violates it)
        Index("uq_sessions_station_active", "station", unique=True,
              sqlite_where=text(_ACTIVE_WHERE), postgresql_where=text(_ACTIVE_WHERE)),
    )

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    protocol: Mapped[str] = mapped_column(String(64))
    variant: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(BigInteger, default=0)
    status: Mapped[str] = mapped_column(String(16), default="created")
    """One of :data:`STATUSES`."""
    join_code: Mapped[str] = mapped_column(String(JOIN_CODE_LENGTH), unique=True)
    """What the tablet URL carries (``/tablet/<join_code>``); unguessable, 8 characters."""
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)
    if TYPE_CHECKING:
        last_seq: int
        """Sequence number of the session's last committed event (0: none yet): read from the
        event log (``MAX(events.seq)``, an index lookup; mapped below :class:`Event`). Until
        migration 0008 a column that every append updated."""
    station: Mapped[str | None] = mapped_column(String(64), default=None)
    """The station (booth) it runs at; None: the default single-booth stack."""
    learner: Mapped[str | None] = mapped_column(String(128), default=None)
    """The learner instance serving it (named in its controls); None: any (none was live)."""

    visit_id: Mapped[int | None] = mapped_column(Integer, default=None, index=True)
    """The study visit whose run step created it (None: a session created by hand); no foreign
    key (migration 0007: SQLite adds one only by copying this table)."""
    visit_step: Mapped[int | None] = mapped_column(Integer, default=None)
    """The visit's step index it runs (several: an interrupted run and its continuation)."""

    participant: Mapped[Participant] = relationship(back_populates="sessions")

    @property
    def participant_kind(self) -> str:
        """The participant's ``kind`` (``real`` or ``simulated``), for the session's pages."""
        return self.participant.kind


class Event(Base):
    """One message of a session, append-only; ``seq`` counts 1, 2, 3, ... per session."""

    __tablename__ = "events"
    __table_args__ = (
        UniqueConstraint("session_id", "seq", name="uq_events_session_seq"),
        CheckConstraint("seq >= 1", name="seq_positive"),
        # A stamped message is stored once (a copy sent again after a recorder gap is not).
        Index("uq_events_producer", "session_id", "producer", "producer_seq", unique=True),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    seq: Mapped[int] = mapped_column(BigInteger)
    mono_ns: Mapped[int] = mapped_column(BigInteger)
    """``time.monotonic_ns()`` of the recording process when the message arrived."""
    wall_ms: Mapped[float] = mapped_column(Float)
    """Wall clock (epoch ms) when the message arrived."""
    topic: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The message as received (a JSON object; stored as JSON text on SQLite)."""
    producer: Mapped[str | None] = mapped_column(String(160), nullable=True)
    """Who sent it: the producer stamp's id (``<service>.<instance>.<boot>``), or None for an
    unstamped message (the study server's own, older records); services/common/outbox.py."""
    producer_seq: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The producer's sequence number of the message (1, 2, 3, ... over its sessions)."""
    image: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    """A camera frame's image as it came (JPEG / PNG bytes), kept only with ``--record-camera``;
    None for every other event. Deferred: read only when asked for (the frames routes)."""


StudySession.last_seq = column_property(  # type: ignore[assignment]
    select(func.coalesce(func.max(Event.seq), 0))
    .where(Event.session_id == StudySession.id)
    .correlate_except(Event)
    .scalar_subquery())


class ReplayResult(Base):
    """The learning curve of one replayed experiment (``lunaa replay``, services/replay).

    ``params_key`` identifies the job's arguments (episodes, advice episodes, evaluation runs,
    base seed, self-confidence, code version), so a re-run with the same arguments finds the
    rows it already has and a run with other arguments does not mistake them for its own.
    """

    __tablename__ = "replay_results"
    __table_args__ = (
        UniqueConstraint("session_id", "variant", "seed", "params_key",
                         name="uq_replay_results_key"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    variant: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(BigInteger)
    params_key: Mapped[str] = mapped_column(String(64))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The job's arguments that ``params_key`` hashes, readable."""
    curve: Mapped[list[float]] = mapped_column(JSON)
    """Mean evaluation return after every episode."""
    mean_return: Mapped[float] = mapped_column(Float)
    """Mean of ``curve``: the per-experiment summary the statistics compare."""
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class AuditEntry(Base):
    """Something done to the records that must stay visible afterwards, e.g. a participant's
    withdrawal: when, by whom and what, never the data itself (no code, no payload)."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    actor: Mapped[str] = mapped_column(String(128))
    """Who did it: ``api <client address>`` (the experimenter token's holder) or ``cli <user>``."""
    action: Mapped[str] = mapped_column(String(64))
    """E.g. ``participant_deleted``."""
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """Counts of what went (sessions, events, replay results) and the participant's numeric
    id; nothing that was recorded about the person."""


class Visit(Base):
    """One participant's visit of a study: the assigned condition, the resolved steps (frozen at
    enrolment) and where the participant is in them. The tablet's ``/visit/<join_code>``."""

    __tablename__ = "visits"
    __table_args__ = (
        CheckConstraint("status IN (" + ", ".join(f"'{s}'" for s in VISIT_STATUSES) + ")",
                        name="status"),
        UniqueConstraint("study_id", "participant_id", name="uq_visits_study_participant"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"), index=True)
    participant_id: Mapped[int | None] = mapped_column(ForeignKey("participants.id"),
                                                       default=None)
    """None once the participant is deleted (withdrawal): the visit's shell stays, status
    ``withdrawn``, so the participant flow still counts it."""
    condition: Mapped[str] = mapped_column(String(64))
    slot: Mapped[int | None] = mapped_column(Integer, default=None)
    """Position in the study's permuted-block list (rule ``block_list``); None otherwise."""
    station: Mapped[str | None] = mapped_column(String(64), default=None)
    join_code: Mapped[str] = mapped_column(String(JOIN_CODE_LENGTH), unique=True)
    status: Mapped[str] = mapped_column(String(16), default="enrolled")
    """One of :data:`VISIT_STATUSES`."""
    step_index: Mapped[int] = mapped_column(Integer, default=0)
    steps: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    """The visit's steps, resolved for its condition (run order, variant) at enrolment."""
    study_version: Mapped[str] = mapped_column(String(64))
    study_sha256: Mapped[str] = mapped_column(String(64))
    enrolled_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)

    study: Mapped[Study] = relationship()
    participant: Mapped[Participant | None] = relationship()


class Consent(Base):
    """A consent given, with the version and the hash of the text the participant read."""

    __tablename__ = "consents"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    consent_version: Mapped[str] = mapped_column(String(64))
    text_sha256: Mapped[str] = mapped_column(String(64))
    given_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Answer(Base):
    """One questionnaire item's answer (one row per item answered)."""

    __tablename__ = "answers"
    __table_args__ = (
        UniqueConstraint("visit_id", "step_index", "item", name="uq_answers_visit_step_item"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    step_index: Mapped[int] = mapped_column(Integer)
    questionnaire: Mapped[str] = mapped_column(String(64))
    item: Mapped[str] = mapped_column(String(64))
    value: Mapped[Any] = mapped_column(JSON)
    """str (single choice, text), list[str] (multiple choice), int (Likert), int/float (number)."""
    answered_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Assignment(Base):
    """The assignment audit: every assignment, reassignment and freed slot, with the rule and
    the counts it saw. No foreign key to the visit, so a deletion leaves it in place."""

    __tablename__ = "assignments"
    __table_args__ = (
        CheckConstraint("event IN (" + ", ".join(f"'{e}'" for e in ASSIGNMENT_EVENTS) + ")",
                        name="event"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"), index=True)
    visit_id: Mapped[int] = mapped_column(Integer)
    event: Mapped[str] = mapped_column(String(16))
    rule: Mapped[str] = mapped_column(String(32))
    counts: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """Per condition ``{completed, active, counted}`` as the rule saw them."""
    result: Mapped[str] = mapped_column(String(64))
    """The condition assigned (or whose slot was freed)."""
    slot: Mapped[int | None] = mapped_column(Integer, default=None)
    reason: Mapped[str] = mapped_column(String(256), default="")
    actor: Mapped[str] = mapped_column(String(128), default="")


__all__ = ["ACTIVE_STATUSES", "ASSIGNMENT_EVENTS", "Answer", "Assignment", "AuditEntry",
           "COMMANDS", "Base", "CODE_PATTERN", "Consent", "Event", "FINAL_STATUSES",
           "JOIN_CODE_LENGTH", "OPEN_STATUSES", "PARTICIPANT_KINDS", "Participant",
           "ReplayResult", "STATUSES", "Study", "StudySession", "UTCDateTime", "VISIT_ACTIVE",
           "VISIT_ENDED_EARLY", "VISIT_FINAL", "VISIT_STATUSES", "Visit", "utcnow"]
