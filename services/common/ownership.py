"""One owner per session and role: which sessions this instance serves, read from ``control``.

Every ``Control`` the study server sends names the session's ``station`` (the booth: its robot
and face feed) and its ``learner`` (docs/PROTOCOL.md §3 control, docs/ARCHITECTURE.md). An
instance that is not named ignores the session silently: its data messages are dropped without
a reject, and if it held the session (another instance took it over) it frees it. Pure: no Zenoh.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Literal

from services.common.messages import Control

MAX_FOREIGN = 10_000
"""Sessions of other owners (and of this one) remembered: a stop forgets one, and beyond this
many the oldest go first."""

Role = Literal["station", "learner"]


class Ownership:
    """The sessions of other owners, from the controls heard (``role``: which field of
    ``Control`` names the owner: ``station`` for robot_sim and cue_fusion, ``learner``)."""

    def __init__(self, role: Role, me: str | None) -> None:
        self.role = role
        self.me = me
        """This instance's station (None: the default, station-less stack) or learner instance."""
        self.foreign: OrderedDict[str, None] = OrderedDict()
        self.mine: OrderedDict[str, None] = OrderedDict()
        """Sessions a control named this instance for (and not stopped since)."""

    def names_me(self, c: Control) -> bool:
        """Whether ``c`` gives its session to this instance."""
        if self.role == "station":
            return c.station == self.me
        return c.learner is None or c.learner == self.me

    def control(self, session_id: str, c: Control) -> bool:
        """Note ``c``; True when this instance serves its session and handles it, False when
        the session is another's (ignore it silently; free it if it was held)."""
        if c.command == "stop":
            self.foreign.pop(session_id, None)
            self.mine.pop(session_id, None)
            return self.names_me(c)
        mine = self.names_me(c)
        _remember(self.mine if mine else self.foreign, session_id)
        (self.foreign if mine else self.mine).pop(session_id, None)
        return mine

    def is_foreign(self, session_id: str) -> bool:
        """A control gave this session to another instance: ignore its messages silently."""
        return session_id in self.foreign


def _remember(d: OrderedDict[str, None], session_id: str) -> None:
    d[session_id] = None
    d.move_to_end(session_id)
    while len(d) > MAX_FOREIGN:
        d.popitem(last=False)
