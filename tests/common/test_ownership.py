"""One owner per session and role: the pure rule (:class:`Ownership`) and the three services
that apply it (robot_sim and cue_fusion by station, the learner by its instance), driven with
decoded messages on nodes with a real Zenoh session."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from services.common import bus
from services.common.keys import SessionKey, Topic
from services.common.messages import Action, AdviceRequest, Control, State
from services.common.ownership import Ownership
from services.common.settings import RobotSimSettings, Settings, ZenohSettings
from services.cue_fusion.node import CueFusionNode
from services.learner.node import LearnerNode
from services.robot_sim.node import RobotSimNode


def ctl(command: str, sid: str = "s1", **kw: object) -> Control:
    return Control(session_id=sid, command=command, protocol="ex1a", **kw)  # type: ignore[arg-type]


def test_station_rule() -> None:
    a = Ownership("station", "booth-a")
    assert a.control("s1", ctl("start", station="booth-a")) and "s1" in a.mine
    assert not a.control("s2", ctl("start", station="booth-b")) and a.is_foreign("s2")
    assert not a.control("s3", ctl("start")) and a.is_foreign("s3")  # no station: not a booth's
    assert not a.control("s2", ctl("stop", station="booth-b")) and not a.is_foreign("s2")
    default = Ownership("station", None)
    assert default.control("s3", ctl("start"))
    assert not default.control("s1", ctl("start", station="booth-a"))


def test_learner_rule_and_hand_over() -> None:
    one = Ownership("learner", "l1")
    assert one.control("s1", ctl("start"))  # no learner named: every learner serves it
    assert one.control("s2", ctl("start", learner="l1"))
    assert not one.control("s2", ctl("resume", learner="l2", replaces_learner="l1"))
    assert one.is_foreign("s2") and "s2" not in one.mine


@pytest.fixture(scope="module")
def z(router: str) -> Iterator[zenoh.Session]:
    with bus.open_session(ZenohSettings(mode="client", connect=[router],
                                        multicast_scouting=False)) as s:
        yield s


def settings(router: str, **kw: object) -> Settings:
    return Settings(zenoh=ZenohSettings(mode="client", connect=[router], multicast_scouting=False),
                    robot_sim=RobotSimSettings(sim="logic", camera=False, action_pace_s=0),
                    **kw)  # type: ignore[arg-type]


def test_robot_serves_only_its_station(router: str, z: zenoh.Session) -> None:
    node = RobotSimNode(z, settings(router, station="booth-a", instance="ra"))
    try:
        key = SessionKey("sb", Topic.CONTROL)
        assert node.handle(key, ctl("start", "sb", station="booth-b")) == []
        act = Action(session_id="sb", episode=0, step=0, state_id=0, action=0, t_q=0.0,
                     source="policy")
        assert node.handle(SessionKey("sb", Topic.ACTION), act) == []  # silently
        assert not node.sessions and not node.rejects.counts
        out = node.handle(SessionKey("sa", Topic.CONTROL), ctl("start", "sa", station="booth-a"))
        assert [type(m) for m in out] == [State] and "sa" in node.sessions
        # a control giving the session to another station frees it here
        node.handle(SessionKey("sa", Topic.CONTROL), ctl("resume", "sa", station="booth-b"))
        assert "sa" not in node.sessions
    finally:
        node.close()


def test_face_feed_serves_only_its_station(router: str, z: zenoh.Session) -> None:
    node = CueFusionNode(z, settings(router, station="booth-a", instance="ca"))
    req = AdviceRequest(session_id="sb", request_id="r1", state_id=0, options=[0],
                        episode=0, step=0)
    assert node.handle(SessionKey("sb", Topic.ADVICE_REQUEST), req, 0.0) == []
    assert "sb" not in node.sessions  # never heard a control naming booth-a: not its session
    node.handle(SessionKey("sb", Topic.CONTROL), ctl("start", "sb", station="booth-b"), 0.0)
    node.handle(SessionKey("sb", Topic.ADVICE_REQUEST), req, 0.0)
    assert "sb" not in node.sessions and node.sessions_for_frame(0.0, 0.0) == []
    node.handle(SessionKey("sa", Topic.CONTROL), ctl("start", "sa", station="booth-a"), 0.0)
    t = req.timestamp_ms
    node.handle(SessionKey("sa", Topic.ADVICE_REQUEST), req.model_copy(
        update={"session_id": "sa"}), t)
    assert "sa" in node.sessions and node.sessions_for_frame(t, t) == ["sa"]
    assert not node.rejects.counts


def test_learner_serves_only_the_sessions_it_is_named_for(router: str,
                                                          z: zenoh.Session) -> None:
    node = LearnerNode(z, settings(router, instance="l1"))
    state = State(session_id="s2", episode=0, step=0, state_id=0, actions=[0])
    node.handle(SessionKey("s2", Topic.CONTROL), ctl("start", "s2", learner="l2"), 0.0)
    assert node.handle(SessionKey("s2", Topic.STATE), state, 0.0) == []
    assert "s2" not in node.sessions and not node.rejects.counts
    node.handle(SessionKey("s1", Topic.CONTROL), ctl("start", "s1", learner="l1"), 0.0)
    assert node.handle(SessionKey("s1", Topic.STATE), state.model_copy(
        update={"session_id": "s1"}), 0.0)
    # the study server hands s1 to another learner: this one frees it
    node.handle(SessionKey("s1", Topic.CONTROL), ctl("resume", "s1", learner="l2",
                                                     replaces_learner="l1"), 0.0)
    assert "s1" not in node.sessions and "s1" not in node.deadlines
