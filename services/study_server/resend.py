"""A start sent again: a session this server started that has not got going gets its start again.

When many sessions start at once, a session's ``start`` or robot_sim's first ``state`` can be
lost or come in the wrong order at the learner (docs/PROTOCOL.md §3 control, "A start sent
again"), and the session would wait for ever. The learner and robot_sim take the same start
again as a no-op for a session they run (robot_sim, waiting for an action, puts its waiting
state again as it was), so putting it again is safe. :class:`StartResender` does it: a session
whose start this process put (:meth:`watch`, called by ``sessions.command`` before the put)
and whose learner has not answered a state (neither an ``advice_request`` nor an ``action``
recorded: robot_sim may have lost the start, or the learner the start or the first state)
``after_s`` later gets the same Control put again (written ahead, a new stamp: one more control
in the record), up to ``tries`` times, each wait twice the one before; then it is logged at
ERROR and counted as given up (``/api/system``: ``starts``).

The signal is the recorder's commit callback (:meth:`on_committed`): one dict lookup per
committed batch, the events looked at only for a session still waiting. A pause, stop or
finish of the session (any other control committed) ends the wait. A session the server found
running at its start (handover) is never watched: only what this process started. The record
is asked (one query) only for a session whose time is up, just before its start is put again.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from services.common.keys import Topic
from services.common.messages import Control

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("services.study_server")
#: Committed topics that say a session got going: the learner answered a state (it asks for
#: advice, or acts at once when the variant takes none). A ``state`` alone is not: robot_sim
#: got the start, the learner may have lost it (or the state).
GOING = frozenset({Topic.ADVICE_REQUEST.value, Topic.ACTION.value})


@dataclass
class _Waiting:
    start: Control
    due: float
    sent_again: int = 0


class StartResender:
    """Puts a session's start again while it has not got going (see the module's doc)."""

    def __init__(self, publish: Callable[[Control], Future[None]],
                 session_factory: sessionmaker[Session], *, after_s: float = 5.0,
                 tries: int = 3, tick_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.publish = publish
        self.session_factory = session_factory
        self.after_s = after_s
        self.tries = tries
        self.tick_s = tick_s
        self.clock = clock
        self._waiting: dict[str, _Waiting] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts: dict[str, int] = {"sent_again": 0, "got_going_after": 0, "given_up": 0}
        """Starts put again, sessions that got going after one, sessions given up on."""
        self.given_up: set[str] = set()
        """Sessions still running and not going after every try (until they stop)."""

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        if self.after_s <= 0 or self._thread is not None:
            return  # off
        self._thread = threading.Thread(target=self._run, name="study-server-resend",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    # --- in -------------------------------------------------------------------------------------
    def watch(self, start: Control) -> None:
        """Watch the session of ``start`` (this server's, about to be put)."""
        if self.after_s <= 0:
            return
        with self._lock:
            self._waiting[start.session_id] = _Waiting(start, self.clock() + self.after_s)
            self.given_up.discard(start.session_id)

    def unwatch(self, session_id: str) -> None:
        with self._lock:
            self._waiting.pop(session_id, None)

    def on_committed(self, session_id: str, events: list[tuple[int, str, Any]]) -> None:
        """The recorder's commit callback (its writer thread): a session waiting is done with
        once an advice request or action of it, or a control other than a start, is committed."""
        if session_id not in self._waiting and session_id not in self.given_up:
            return  # the hot path: every other session's commit
        for _seq, topic, payload in events:
            if topic in GOING or (topic == Topic.CONTROL.value and isinstance(payload, dict)
                                  and payload.get("command") != "start"):
                with self._lock:
                    w = self._waiting.pop(session_id, None)
                    self.given_up.discard(session_id)
                if w is not None and w.sent_again and topic in GOING:
                    self.counts["got_going_after"] += 1
                    log.warning("session %s got going after its start was sent again (%d "
                                "time(s))", session_id, w.sent_again)
                return

    # --- the check, once a tick ------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(self.tick_s):
            try:
                self.check()
            except Exception:  # noqa: BLE001 - the next tick tries again
                log.exception("start re-send check failed")

    def check(self) -> None:
        """Put again the start of each session whose time is up and that has not got going."""
        now = self.clock()
        with self._lock:
            due = [(sid, w) for sid, w in self._waiting.items() if w.due <= now]
        for sid, w in due:
            if not self._still_stalled(sid):
                self.unwatch(sid)
                continue
            if w.sent_again >= self.tries:
                self.unwatch(sid)
                with self._lock:
                    self.given_up.add(sid)
                self.counts["given_up"] += 1
                log.error("session %s: no advice request nor action %g s after its start, sent %d "
                          "more time(s); "
                          "the session does not get going (check the learner and robot_sim; "
                          "pause and resume it, or stop it)", sid, self._span(w.sent_again),
                          w.sent_again)
                continue
            w.sent_again += 1
            w.due = now + self.after_s * 2 ** w.sent_again
            self.counts["sent_again"] += 1
            log.warning("session %s: no advice request nor action %g s after its start: "
                        "start sent again (%d of %d)", sid, self._span(w.sent_again - 1),
                        w.sent_again, self.tries)
            try:
                self.publish(w.start).add_done_callback(functools.partial(_log_failed,
                                                                          session_id=sid))
            except Exception:  # noqa: BLE001 - the bus is down: the next try may do
                log.exception("session %s: could not put its start again", sid)

    def _span(self, sent: int) -> float:
        """Seconds from the start to the check after ``sent`` starts put again."""
        return float(self.after_s * (2 ** (sent + 1) - 1))

    def _still_stalled(self, session_id: str) -> bool:
        """From the record: the session is running and has no advice request nor action."""
        from storage import repo

        with self.session_factory() as db:
            s = repo.get_session(db, session_id=session_id)
            if s is None or s.status != "running":
                return False
            return not repo.list_events(db, session_id=session_id, topics=sorted(GOING),
                                        limit=1)


def _log_failed(done: Future[None], session_id: str) -> None:
    err = done.exception()
    if err is not None:
        log.error("session %s: its start sent again was not published: %s", session_id, err)
