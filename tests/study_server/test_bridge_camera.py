"""The bridge's latest camera frame per session: kept for a page that (re)connects, never a
play's, and bounded (the least recently pictured session goes first)."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import pytest

from services.common import bus
from services.common.keys import SessionKey, Topic
from services.common.messages import CameraFrame
from services.common.settings import ZenohSettings
from services.study_server import bridge as bridge_module
from services.study_server.bridge import Bridge, Camera


@pytest.fixture
def bridge(router: str) -> Iterator[Bridge]:
    """A bridge that has not started (no recorder): only its camera path, fed by hand."""
    with bus.open_session(ZenohSettings(mode="client", connect=[router],
                                        multicast_scouting=False)) as z:
        b = Bridge(z, session_factory=None)  # type: ignore[arg-type]  # no database used
        loop = asyncio.new_event_loop()
        b._loop = loop
        yield b
        loop.close()


def picture(b: Bridge, sid: str, step: int) -> None:
    b._on_camera(SessionKey(sid, Topic.CAMERA),
                 CameraFrame(session_id=sid, episode=0, step=step, width=2, height=2,
                             image=b"jpeg"))


def test_a_plays_frames_reach_its_watchers_but_are_not_kept(bridge: Bridge) -> None:
    lst = bridge.listen("play-0123abcd")
    picture(bridge, "play-0123abcd", 4)
    assert bridge.latest_camera("play-0123abcd") is None
    bridge._drain_handoff()  # what the event loop runs
    item = lst.queue.get_nowait()
    assert isinstance(item, Camera) and item.step == 4


def test_the_least_recently_pictured_session_goes_first(
        bridge: Bridge, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bridge_module, "LATEST_CAMERA_KEPT", 3)
    for sid in ("s-a", "s-b", "s-c"):
        picture(bridge, sid, 1)
    picture(bridge, "s-a", 2)  # s-a pictured again: s-b is now the oldest
    picture(bridge, "s-d", 1)
    assert bridge.latest_camera("s-b") is None
    assert [getattr(bridge.latest_camera(s), "step", None) for s in ("s-a", "s-c", "s-d")] \
        == [2, 1, 1]
