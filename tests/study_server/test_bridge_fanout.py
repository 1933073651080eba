"""What the bridge hands the event loop: a tablet's listener only the topics its page shows, a
camera payload as it came over Zenoh, and a session's last episode learnt from its committed
``start`` (so its earlier episodes need no query)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_key
from services.common.messages import CAMERA_HEADER, Control
from services.common.settings import ZenohSettings
from services.protocols import load_protocol, planned_episodes
from services.study_server.api.routes.tablet import TABLET_TOPICS
from services.study_server.bridge import Bridge, Camera, Events
from storage.recorder import decode_live


@pytest.fixture
def z(router: str) -> Iterator[zenoh.Session]:
    with bus.open_session(ZenohSettings(mode="client", connect=[router],
                                        multicast_scouting=False)) as session:
        yield session


@pytest.fixture
def bridge(z: zenoh.Session) -> Iterator[Bridge]:
    """A bridge that has not started (no recorder): its fan-out, fed by hand."""
    b = Bridge(z, session_factory=None)  # type: ignore[arg-type]  # no database used
    loop = asyncio.new_event_loop()
    b._loop = loop
    yield b
    b._db_worker.shutdown(wait=True)
    loop.close()


def drained(b: Bridge, *listeners: object) -> list[list[object]]:
    b._drain_handoff()  # what the event loop runs
    out = []
    for lst in listeners:
        q = lst.queue  # type: ignore[attr-defined]
        out.append([q.get_nowait() for _ in range(q.qsize())])
    return out


def test_a_tablet_gets_only_the_topics_it_shows(bridge: Bridge) -> None:
    tablet = bridge.listen("s-fan", TABLET_TOPICS)
    dashboard = bridge.listen("s-fan")
    bridge._on_committed("s-fan", [(1, "certainty", {"c": 1}), (2, "transition", {"t": 2})])
    bridge._on_committed("s-fan", [(3, "certainty", {"c": 3}), (4, "action", {"a": 4}),
                                   (5, "camera", {"step": 5})])
    tab, dash = drained(bridge, tablet, dashboard)
    assert tab == [Events([(4, "action", {"a": 4})])]
    assert [[e[0] for e in item.batch] for item in dash] == [[1, 2], [3, 4, 5]]  # type: ignore[attr-defined]


def test_a_commit_no_tablet_shows_does_not_wake_the_loop(bridge: Bridge) -> None:
    bridge.listen("s-quiet", TABLET_TOPICS)
    bridge._on_committed("s-quiet", [(1, "certainty", {}), (2, "trust", {})])
    assert bridge._handoff == []
    bridge._on_committed("s-quiet", [(3, "episode", {"episode": 0})])
    assert [sid for sid, _item in bridge._handoff] == ["s-quiet"]


def test_a_camera_payload_reaches_the_page_as_it_came(z: zenoh.Session, router: str,
                                                      bridge: Bridge) -> None:
    # as the recorder's subscriber hands live samples to the bridge (Recorder.on_live)
    sub = z.declare_subscriber(build_key("s-cam", Topic.CAMERA), lambda sample: (
        bridge._on_live_sample(str(sample.key_expr), sample.payload.to_bytes(),
                               decode_live(str(sample.key_expr), sample.payload.to_bytes()))))
    lst = bridge.listen("s-cam")
    # a header with a field this server does not know (the page ignores it) and an image
    head = (b'{"schema_version":1,"session_id":"s-cam","episode":2,"step":3,"width":2,'
            b'"height":2,"encoding":"jpeg","camera_format":2,"lens":"wide"}')
    payload = CAMERA_HEADER.pack(len(head)) + head + b"\xff\xd8jpeg bytes\xff\xd9"
    bad = b'{"camera_format":1}'  # refused, never forwarded
    with bus.open_session(ZenohSettings(mode="client", connect=[router],
                                        multicast_scouting=False)) as robot:
        time.sleep(0.5)  # the subscription reaches the router
        robot.put(build_key("s-cam", Topic.CAMERA), bad)
        robot.put(build_key("s-cam", Topic.CAMERA), payload)
        deadline = time.monotonic() + 10
        while not bridge._handoff and time.monotonic() < deadline:
            time.sleep(0.01)
    sub.undeclare()
    [items] = drained(bridge, lst)
    assert items == [Camera(payload, 2, 3, False)]
    assert bridge.latest_camera("s-cam") == Camera(payload, 2, 3, False)
    assert bridge.rejects.total == 1


@pytest.mark.parametrize("run", [None, 1])
def test_a_committed_start_tells_the_last_episode(bridge: Bridge, run: int | None) -> None:
    sid = f"s-start-{run}"
    bridge._on_committed(sid, [(1, "control", {"command": "start", "protocol": "ex2",
                                               "run": run})])
    bridge._db_worker.submit(lambda: None).result(10)  # the status worker has run it
    end = max(p.index for p in planned_episodes(load_protocol("ex2"), run))
    assert bridge._last_episode[sid] == end
    assert not bridge._may_finish(sid, end - 1)  # no query for an earlier episode
    assert bridge._may_finish(sid, end)


def test_a_start_of_an_unknown_protocol_leaves_the_rule_to_the_record(bridge: Bridge) -> None:
    bridge._on_committed("s-odd", [(1, "control", {"command": "start", "protocol": "nope"})])
    bridge._db_worker.submit(lambda: None).result(10)
    assert "s-odd" not in bridge._last_episode
    assert bridge._may_finish("s-odd", 0)  # finish_if_done reads the session


def test_a_stop_forgets_the_last_episode_though_its_start_was_noted_later(
        bridge: Bridge) -> None:
    gate = threading.Event()
    bridge._db_worker.submit(gate.wait, 10)  # the status worker is busy (a finish rule's query)
    bridge._on_committed("s-brief", [(1, "control", {"command": "start", "protocol": "ex2"})])
    bridge._put(Control(session_id="s-brief", command="stop"), 1)  # its stop, committed
    gate.set()
    bridge._db_worker.submit(lambda: None).result(10)
    assert "s-brief" not in bridge._last_episode  # a stopped session leaves nothing behind
