"""The pure schedule of ``lunaa play``: recorded events, their timing, speed, pause and seek.

Time is passed in (seconds of a monotonic clock), so the schedule is tested without sleeping.
An event recorded ``d`` ns after the anchor event is due ``d / 1e9 / speed`` s after the anchor
was played; pausing freezes the schedule, resuming or seeking re-anchors it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class RecordedEvent:
    """One recorded message: its order, receipt time, topic, payload and the episode it is in."""

    seq: int
    mono_ns: int
    topic: str
    payload: dict[str, Any]
    episode: int


def with_episodes(rows: Iterable[tuple[int, int, str, dict[str, Any]]]) -> list[RecordedEvent]:
    """Attach an episode to every ``(seq, mono_ns, topic, payload)``: the ``episode`` field of the
    payload when it has one, else the episode of the event before it (0 at the start)."""
    out: list[RecordedEvent] = []
    episode = 0
    for seq, mono_ns, topic, payload in rows:
        value = payload.get("episode") if isinstance(payload, dict) else None
        if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
            episode = value
        out.append(RecordedEvent(seq, int(mono_ns), topic, payload, episode))
    return out


@dataclass
class Player:
    """Plays ``events`` in order; ``speed`` 2 is twice as fast, ``speed`` 0 as fast as possible.

    ``topics`` keeps only those topics (None: all). Commands: :meth:`pause`, :meth:`resume`,
    :meth:`toggle`, :meth:`seek_episode`; :meth:`due` returns what is due at ``now``.
    """

    events: Sequence[RecordedEvent]
    speed: float = 1.0
    topics: frozenset[str] | None = None
    index: int = 0
    paused: bool = False
    _anchor_now: float | None = field(default=None, repr=False)
    _anchor_ns: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        if self.speed < 0:
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {self.speed}")
        if self.topics is not None:
            self.events = [e for e in self.events if e.topic in self.topics]

    @property
    def finished(self) -> bool:
        return self.index >= len(self.events)

    @property
    def episodes(self) -> list[int]:
        return sorted({e.episode for e in self.events})

    def _anchor(self, now: float) -> None:
        self._anchor_now = now
        self._anchor_ns = self.events[self.index].mono_ns if not self.finished else 0

    def _due_at(self, event: RecordedEvent) -> float:
        assert self._anchor_now is not None
        if self.speed == 0:
            return self._anchor_now
        return self._anchor_now + (event.mono_ns - self._anchor_ns) / 1e9 / self.speed

    def due(self, now: float) -> list[RecordedEvent]:
        """Every event due at ``now`` (none while paused), advancing the position."""
        if self.paused or self.finished:
            return []
        if self._anchor_now is None:
            self._anchor(now)
        out = []
        while not self.finished and self._due_at(self.events[self.index]) <= now:
            out.append(self.events[self.index])
            self.index += 1
        return out

    def wait_s(self, now: float) -> float | None:
        """Seconds until the next event is due; None when paused or finished."""
        if self.paused or self.finished:
            return None
        if self._anchor_now is None:
            return 0.0
        return max(0.0, self._due_at(self.events[self.index]) - now)

    def pause(self) -> None:
        self.paused = True

    def resume(self, now: float) -> None:
        """Continue from the next event, due at once; the gaps after it keep their length."""
        if self.paused:
            self.paused = False
            self._anchor(now)

    def toggle(self, now: float) -> None:
        if self.paused:
            self.resume(now)
        else:
            self.pause()

    def seek_episode(self, episode: int, now: float) -> None:
        """Jump to the first event of ``episode`` (or the first later one); raise if none."""
        for i, e in enumerate(self.events):
            if e.episode >= episode:
                self.index = i
                self._anchor(now)
                return
        raise ValueError(f"no events at or after episode {episode}; recorded episodes: "
                         f"{self.episodes[0] if self.events else '-'}..."
                         f"{self.episodes[-1] if self.events else '-'}")
