"""The pure schedule of lunaa play: timing, speed, pause, seek, topic filter."""

from __future__ import annotations

import pytest

from services.play.player import Player, with_episodes

ROWS = [
    (1, 0, "control", {"command": "start"}),
    (2, 1_000_000_000, "state", {"episode": 0, "step": 0}),
    (3, 1_500_000_000, "action", {"episode": 0}),
    (4, 3_000_000_000, "state", {"episode": 1, "step": 0}),
    (5, 3_200_000_000, "camera", {"episode": 1}),
    (6, 4_000_000_000, "trust", {}),
]


def test_episodes_carry_forward() -> None:
    events = with_episodes(ROWS)
    assert [e.episode for e in events] == [0, 0, 0, 1, 1, 1]


def test_original_timing_and_speed() -> None:
    p = Player(with_episodes(ROWS), speed=1.0)
    assert [e.seq for e in p.due(100.0)] == [1]
    assert p.wait_s(100.0) == pytest.approx(1.0)
    assert p.due(100.9) == []
    assert [e.seq for e in p.due(101.6)] == [2, 3]
    fast = Player(with_episodes(ROWS), speed=2.0)
    fast.due(0.0)
    assert [e.seq for e in fast.due(0.75)] == [2, 3]
    assert [e.seq for e in Player(with_episodes(ROWS), speed=0).due(0.0)] == [1, 2, 3, 4, 5, 6]


def test_pause_freezes_and_resume_keeps_gaps() -> None:
    p = Player(with_episodes(ROWS))
    p.due(0.0)
    p.pause()
    assert p.due(50.0) == [] and p.wait_s(50.0) is None
    p.resume(50.0)
    assert [e.seq for e in p.due(50.0)] == [2]  # the next event at once
    assert p.due(50.4) == []
    assert [e.seq for e in p.due(50.5)] == [3]  # then the recorded 0.5 s gap


def test_seek_and_filter() -> None:
    p = Player(with_episodes(ROWS), topics=frozenset({"state", "trust"}))
    p.seek_episode(1, 10.0)
    assert [e.seq for e in p.due(10.0)] == [4]
    assert [e.seq for e in p.due(11.0)] == [6]
    assert p.finished
    with pytest.raises(ValueError, match="no events at or after episode 7"):
        p.seek_episode(7, 12.0)
    with pytest.raises(ValueError, match="speed"):
        Player([], speed=-1)
