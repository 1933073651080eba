"""A session's lifecycle in a service, the same for the learner, robot_sim and cue_fusion: what a
``control`` (start, pause, resume, stop) does to the service's sessions.

:class:`SessionLifecycle` holds the rules once: a control that names another instance frees
the session here (:class:`~services.common.ownership.Ownership`); ``start`` starts it; a
control for a session this process does not have re-attaches it when the service can (a
restarted process, a take-over) and is rejected as ``unknown_session`` otherwise; ``stop``
stops it; a start again of a session it runs by that same start (protocol, variant, seed, run)
resets nothing, for a service that says what it does then (``started_again``: docs/PROTOCOL.md
§3, "A start sent again"); a pause or resume of a session held for the recorder
(:class:`~services.common.outbox.SessionHolds`) is only noted, for when the hold ends
("held while paused", :func:`note_while_held`); else the session pauses or resumes. Each
service passes what start, re-attach, pause, resume and stop mean for it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from services.common.messages import Control, Message, Rejected
from services.common.outbox import SessionHolds
from services.common.ownership import Ownership

S = TypeVar("S")
log = logging.getLogger(__name__)


def started_as(c: Control) -> tuple[Any, ...]:
    """What a start names: a start naming the same again is the same start, sent again."""
    return (c.protocol, c.variant, c.seed, c.run)


def note_while_held(holds: SessionHolds | None, session_id: str, command: str) -> bool:
    """A pause or resume of a held session is what to do once the hold ends (a session the
    experimenter paused stays paused then): noted, True; False when the session is not held
    or the command is neither."""
    if holds is None or command not in ("pause", "resume"):
        return False
    held = holds.held.get(session_id)
    if held is None:
        return False
    held.was_paused = command == "pause"
    return True


def _nothing(_c: Control) -> str:
    return ""


@dataclass
class SessionLifecycle(Generic[S]):
    """One service's answer to ``control`` messages (see the module docstring)."""

    owners: Ownership
    sessions: Mapping[str, S]
    holds: SessionHolds | None
    start: Callable[[str, Control], list[Message]]
    reattach: Callable[[str, Control, float], list[Message] | None]
    """The messages of a re-attached session, or None when this control cannot re-attach."""
    pause: Callable[[S], None]
    resume: Callable[[S, Control, float], list[Message]]
    stop: Callable[[str], None]
    free: Callable[[str, Control], None]
    """A control gave the session to another instance: forget it here."""
    unknown_hint: Callable[[Control], str] = _nothing
    """Appended to the ``unknown_session`` reason (how to re-attach)."""
    started_again: Callable[[str], list[Message]] | None = None
    """What a start of a session this process runs by that same start sends (nothing is
    reset); None: every start starts the session anew."""
    started_by: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    """Session -> what its start named (:func:`started_as`), while it runs here."""
    duplicate_starts: int = 0
    """Starts of a session running here by the same start: nothing reset (logged at INFO)."""

    def note_started(self, session_id: str, c: Control) -> None:
        """The session runs here by ``c`` (after its start, or a re-attach that names one)."""
        if self.started_again is not None and session_id in self.sessions:
            self.started_by[session_id] = started_as(c)

    def forget(self, session_id: str) -> None:
        """The session no longer runs here."""
        self.started_by.pop(session_id, None)

    def control(self, session_id: str, c: Control, now: float) -> list[Message]:
        """What to send for ``c`` (``now``: epoch ms); :class:`Rejected` for a session this
        process does not have and cannot re-attach."""
        if not self.owners.control(session_id, c):
            self.free(session_id, c)
            return []
        if c.command == "start":
            if self.started_again is not None and session_id in self.sessions \
                    and self.started_by.get(session_id) == started_as(c):
                self.duplicate_starts += 1
                log.info("session %s: a start again, as it runs already (%d so far): nothing "
                         "reset", session_id, self.duplicate_starts)
                return self.started_again(session_id)
            started = self.start(session_id, c)
            self.note_started(session_id, c)
            return started
        s = self.sessions.get(session_id)
        if s is None:
            out = self.reattach(session_id, c, now)
            if out is not None:
                return out
            raise Rejected("unknown_session", f"{c.command} for unknown session "
                                              f"{session_id!r}{self.unknown_hint(c)}")
        if c.command == "stop":
            self.stop(session_id)
            return []
        if note_while_held(self.holds, session_id, c.command):
            return []
        if c.command == "pause":
            self.pause(s)
            return []
        return self.resume(s, c, now)
