"""robot_sim node over real Zenoh on loopback: episodes driven by actions, rejects, pybullet."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_key, liveliness_wildcard
from services.common.messages import (
    Action,
    CameraFrame,
    Control,
    Episode,
    State,
    Transition,
    encode,
)
from services.common.polling import wait_until
from services.common.settings import RobotSimSettings, Settings, ZenohSettings
from services.protocols import load_protocol
from services.robot_sim import node as rn
from services.robot_sim.sorting import DROP, GO_TO_OBJECT, GRASP
from tests.robot_sim.harness import LAB_SORTING, Session, running

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
WAIT = 10.0
EX1A = load_protocol("ex1a")
EX1A_TERMINAL = {1: 2, 2: 3}
"""EMPTY/AT-BOX-1 and EMPTY/AT-BOX-2: where a drop leaves the arm (two boxes)."""

LAB_GRID = """
name: grid
title: gridworld
task: gridworld
gridworld: {layout: default, episodes: 2}
feedback_after_episode: false
may_reject_advice: false
instructions: reach the goal
"""


def client_settings(ep: str) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=[ep], multicast_scouting=False)


@pytest.fixture(scope="module")
def z(router: str) -> Iterator[zenoh.Session]:
    with bus.open_session(client_settings(router)) as s:
        yield s


@pytest.fixture(scope="module")
def node(router: str, z: zenoh.Session, tmp_path_factory: pytest.TempPathFactory,
         ) -> Iterator[rn.RobotSimNode]:
    labs = tmp_path_factory.mktemp("protocols")
    (labs / "tiny.yaml").write_text(LAB_SORTING)
    (labs / "grid.yaml").write_text(LAB_GRID)
    settings = Settings(zenoh=client_settings(router), instance="t-logic", protocol_dir=labs,
                        robot_sim=RobotSimSettings(sim="logic", camera=True, camera_width=320,
                                                   camera_height=240, camera_encoding="png",
                                                   action_pace_s=0))
    with running(settings, z) as n:
        yield n


def sort_into(box: int) -> list[int]:
    return [GO_TO_OBJECT, GRASP, 2 + box, DROP]


def test_episodes_rewards_and_camera(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    s = Session(z, "s-play")
    first = s.start("ex1a", seed=1)
    plan = EX1A.plan()
    assert (first.episode, first.step, first.state_id) == (0, 0, 0)
    assert first.actions == [0, 3, 4]
    assert first.action_names == ["GO-TO-OBJECT", "GO-TO-BOX-1", "GO-TO-BOX-2"]
    assert first.state_name == "EMPTY/AT-HOME" and first.object_id == plan[0].object_id
    assert first.run == 0 and first.phase == "advice"
    # Episode 0: the correct box.
    good = EX1A.correct_box_for(plan[0].object_id)
    ts = s.play(sort_into(good))
    assert [t.reward for t in ts] == [0.0, 0.0, 0.0, 10.0]
    assert [t.done for t in ts] == [False, False, False, True]
    assert ts[1].sensed_weight == EX1A.object(plan[0].object_id).weight
    assert [t.step for t in ts] == [0, 1, 2, 3] and ts[3].request_id == "r0x3"
    states = s.of(State)
    assert [t.next_state_id for t in ts[:3]] == [n.state_id for n in states[1:4]]
    assert ts[3].next_state_id == EX1A_TERMINAL[good] and states[4].state_id == 0
    ep = wait_until(lambda: s.of(Episode), what="episode")[0]
    assert ep.episode == 0 and ep.return_ == 10.0 and ep.steps == 4 and ep.success
    assert ep.feedback_shown is False and ep.object_id == plan[0].object_id and ep.run == 0
    # Episode 1 starts at home with the next object; the wrong box gives -10.
    nxt = s.state()
    assert (nxt.episode, nxt.step, nxt.state_id, nxt.object_id) == (1, 0, 0, plan[1].object_id)
    wrong = 3 - EX1A.correct_box_for(plan[1].object_id)
    ts = s.play(sort_into(wrong))
    assert ts[-1].reward == -10.0 and ts[-1].done
    ep1 = wait_until(lambda: s.of(Episode)[1:], what="episode 1")[0]
    assert ep1.return_ == -10.0 and ep1.success is False
    assert s.state().episode == 2 and s.state().object_id == plan[2].object_id
    # A picture of every state entered, each received before its state: episode 0's five
    # (home, object, lifted, at the box, dropped), episode 1's five, episode 2's first.
    frames = s.of(CameraFrame)
    assert [(f.episode, f.step) for f in frames] == [(0, k) for k in range(5)] + [
        (1, k) for k in range(5)] + [(2, 0)]
    order = [(type(m), m.episode, m.step) for m in s.msgs if isinstance(m, (CameraFrame, State))]
    for st in s.of(State):
        assert order.index((CameraFrame, st.episode, st.step)) < order.index(
            (State, st.episode, st.step))
    png = frames[-1].image
    assert png[:8] == b"\x89PNG\r\n\x1a\n"  # the lab's node sends PNG, 320x240
    assert struct.unpack(">II", png[16:24]) == (320, 240) and not frames[-1].motion
    s.control("stop")
    s.close()


def test_bad_actions_are_rejected_and_the_node_lives_on(node: rn.RobotSimNode,
                                                        z: zenoh.Session) -> None:
    s = Session(z, "s-bad")
    st = s.start("ex1a")
    rejects = node.rejects
    before = rejects.counts

    def bad(**kw: Any) -> None:
        fields = {"session_id": "s-bad", "episode": st.episode, "step": st.step,
                  "state_id": st.state_id, "action": GO_TO_OBJECT, "source": "policy", **kw}
        bus.send(z, Action(**fields))

    bad(step=5)  # not the robot's step
    bad(episode=3)
    bad(state_id=7)  # not the robot's state
    bad(action=GRASP)  # not possible at home
    bad(action=99)  # no such action
    bad(session_id="s-nobody")
    key = build_key("s-bad", Topic.ACTION)
    z.put(key, b"{not json")
    z.put(key, encode(Action(session_id="s-bad", state_id=0, action=0, source="policy"))
          .replace(b'"schema_version":1', b'"schema_version":9'))
    bus.send(z, Control(session_id="s-bad", command="start", protocol="no-such-protocol"))

    def grew(reason: str, by: int = 1) -> bool:
        return rejects[reason] >= before.get(reason, 0) + by

    wait_until(lambda: all(grew(r) for r in ("action_not_possible", "unknown_action",
                                              "unknown_session", "not_json", "schema_version",
                                              "state_mismatch", "bad_protocol"))
               and grew("stale_action", 2), what="rejects")
    assert not s.of(Transition)
    # The node lives on; the session was not touched by the failed restart.
    t = s.act(GO_TO_OBJECT, st)
    assert t.next_state_id == 1 and t.reward == 0.0
    s.act(GRASP)
    bus.send(z, Action(session_id="s-bad", episode=0, step=1, state_id=1, action=GRASP,
                       source="policy"))  # the same action again: now stale
    wait_until(lambda: grew("stale_action", 3), what="duplicate rejected")
    assert len(s.of(Transition)) == 2
    s.control("stop")
    s.close()


def test_pause_holds_the_action_until_resume_then_stop(node: rn.RobotSimNode,
                                                       z: zenoh.Session) -> None:
    s = Session(z, "s-pause")
    st = s.start("ex1a")
    s.control("pause")
    wait_until(lambda: node.sessions["s-pause"].paused, what="paused")
    s.act(GO_TO_OBJECT, st, wait=False)
    wait_until(lambda: node.sessions["s-pause"].held is not None, what="the action held")
    assert not s.of(Transition)
    s.control("resume")
    t = wait_until(lambda: s.of(Transition), what="held action executed")[0]
    assert t.next_state_id == 1
    s.control("stop")
    wait_until(lambda: "s-pause" not in node.sessions, what="session dropped")
    before = node.rejects["unknown_session"]
    s.act(GRASP, wait=False)
    wait_until(lambda: node.rejects["unknown_session"] > before, what="unknown session")
    s.close()


def test_a_resume_sends_no_state_again(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    """The study server's resume (protocol, episode, the handover for a learner that lost the
    session) leaves the robot waiting: its state is not sent again, one per step."""
    s = Session(z, "s-once")
    st = s.start("ex1a")
    s.control("pause")
    wait_until(lambda: node.sessions["s-once"].paused, what="paused")
    bus.send(z, Control(session_id="s-once", command="resume", protocol="ex1a", episode=0))
    wait_until(lambda: not node.sessions["s-once"].paused, what="resumed")
    s.act(GO_TO_OBJECT, st)  # its transition follows anything the resume had made the robot send
    assert [(m.episode, m.step) for m in s.of(State)] == [(0, 0), (0, 1)]
    s.control("stop")
    s.close()


def test_a_duplicate_start_is_ignored(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    """The same start again (a re-sent one) does not reset the session: the robot puts the
    state it waits on (and its picture) again as it was, for a learner that never got it; a
    start naming another seed starts it afresh, as before."""
    s = Session(z, "s-twice")
    st = s.start("ex1a", seed=3)
    s.act(GO_TO_OBJECT, st)
    n_camera = len(s.of(CameraFrame))
    before = node.duplicate_starts
    bus.send(z, Control(session_id="s-twice", command="start", protocol="ex1a", seed=3))
    wait_until(lambda: len(s.of(State)) == 3, what="the waiting state put again")
    assert node.duplicate_starts == before + 1
    states = s.of(State)
    assert states[2] == states[1] and (states[1].episode, states[1].step) == (0, 1)
    cameras = s.of(CameraFrame)
    assert len(cameras) == n_camera + 1 and cameras[-1] == cameras[-2]
    s.act(GRASP)  # goes on from step 1
    assert [(m.episode, m.step) for m in s.of(State)] == [(0, 0), (0, 1), (0, 1), (0, 2)]
    bus.send(z, Control(session_id="s-twice", command="start", protocol="ex1a", seed=4))
    wait_until(lambda: len(s.of(State)) == 5, what="a state of the new start")
    assert (s.of(State)[-1].episode, s.of(State)[-1].step) == (0, 0)
    assert node.duplicate_starts == before + 1
    s.control("stop")
    s.close()


def test_truncation_ends_the_episode(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    s = Session(z, "s-trunc")
    s.start("tiny")
    ts = s.play([3, 4, 3, 4])  # never drops: max_steps_per_episode 4
    assert [t.truncated for t in ts] == [False, False, False, True]
    assert not any(t.done for t in ts)
    ep = wait_until(lambda: s.of(Episode), what="episode")[0]
    assert ep.return_ == 0.0 and ep.success is False and ep.steps == 4 and ep.feedback_shown
    # Last episode of the lab protocol: b (HIGH) into box 1, then nothing more.
    assert s.state().episode == 1 and s.state().object_id == "b"
    ts = s.play(sort_into(1), final=True)
    assert ts[-1].reward == 10.0
    wait_until(lambda: len(s.of(Episode)) == 2, what="last episode")
    assert node.sessions["s-trunc"].finished  # no third episode (test_session checks no state)
    before = node.rejects["session_finished"]
    s.act(GO_TO_OBJECT, s.of(State)[0], wait=False)
    wait_until(lambda: node.rejects["session_finished"] > before, what="finished reject")
    assert s.state().episode == 1
    s.control("stop")
    s.close()


def test_sessions_run_side_by_side(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    ss = [Session(z, f"s-many-{i}") for i in range(3)]
    for s in ss:
        s.start("ex2", run=1)
    for s in ss:
        st = s.state()
        assert st.episode == 4 and st.phase == "run-1" and st.run == 1
        assert st.actions == [0, 3, 4, 5]  # three boxes
    ex2 = load_protocol("ex2")
    for a_i in range(4):
        for i, s in enumerate(ss):  # interleaved: one step of each session in turn
            box = ex2.correct_box_for(s.state().object_id) if i != 1 else 2  # medium is wrong
            s.act(sort_into(box)[a_i])
    for i, s in enumerate(ss):
        ep = wait_until(lambda s=s: s.of(Episode), what="episode")[0]
        assert ep.return_ == (-10.0 if i == 1 else 10.0) and ep.feedback_shown
        s.control("stop")
        s.close()


def test_gridworld_protocol(node: rn.RobotSimNode, z: zenoh.Session) -> None:
    s = Session(z, "s-grid")
    st = s.start("grid", seed=3)
    assert st.actions == [0, 1, 2, 3] and st.action_names == ["UP", "DOWN", "LEFT", "RIGHT"]
    t = s.act(0)
    assert t.reward in (-1.0, 100.0, -100.0)
    assert not s.of(CameraFrame)  # no picture of the gridworld (it would precede the states)
    s.control("stop")
    s.close()


def test_pybullet_service_subprocess(router: str, z: zenoh.Session, tmp_path: Path) -> None:
    log_path = tmp_path / "robot_sim.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "service", "robot_sim", "--mode", "client",
             "--connect", router, "--sim", "pybullet"], cwd=ROOT, stdout=log,
            stderr=subprocess.STDOUT, env={**os.environ, "LUNAA__INSTANCE": "t-physics",
                                           "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0",
                                           "LUNAA__ROBOT_SIM__MOTION_FRAMES": "0"})
    token = "lunaa/v1/services/robot_sim/t-physics"
    try:
        wait_until(lambda: token in bus.alive(z, liveliness_wildcard("robot_sim"), 1.0)
                   or proc.poll() is not None, 30, "pybullet token")
        assert proc.poll() is None, log_path.read_text()
        s = Session(z, "s-physics")
        st = s.start("ex1a")
        obj = EX1A.object(st.object_id)
        ts = s.play(sort_into(EX1A.correct_box_for(obj.id)))
        assert ts[1].sensed_weight == obj.weight  # sensed from the constraint force
        assert ts[-1].reward == 10.0 and ts[-1].done
        # the module's logic node serves this session too (PNG): the physics frames are JPEG,
        # the defaults, 640x480
        def physics() -> list[CameraFrame]:
            return [f for f in s.of(CameraFrame) if f.encoding == "jpeg"]

        frames = wait_until(lambda: len(physics()) >= 6 and physics(), 10, "camera frames")
        assert [(f.episode, f.step) for f in frames[:6]] == [(0, k) for k in range(5)] + [(1, 0)]
        assert frames[0].image[:2] == b"\xff\xd8"
        assert (frames[0].width, frames[0].height) == (640, 480)
        s.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(20)
    assert rc == 0, log_path.read_text()
    wait_until(lambda: token not in bus.alive(z, liveliness_wildcard("robot_sim"), 1.0), 10,
               "token gone")


def test_resume_with_an_episode_reattaches_an_unknown_session(node: rn.RobotSimNode,
                                                              z: zenoh.Session) -> None:
    s = Session(z, "s-reattach")
    before = node.rejects["bad_episode"]
    bus.send(z, Control(session_id="s-reattach", command="resume", protocol="ex1a",
                        episode=999))
    wait_until(lambda: node.rejects["bad_episode"] > before, what="an episode not in the plan")
    assert "s-reattach" not in node.sessions
    bus.send(z, Control(session_id="s-reattach", command="resume", protocol="ex1a", episode=3))
    st = wait_until(lambda: s.of(State), what="the re-attached session's first state")[0]
    assert (st.episode, st.step, st.state_id) == (3, 0, 0)
    t = s.act(GO_TO_OBJECT, st)
    assert (t.episode, t.next_state_id) == (3, 1)
    s.control("stop")
    s.close()
