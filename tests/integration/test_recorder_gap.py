"""No unrecorded steps: learner and robot_sim pause a session while no recorder is alive."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.messages import Control
from services.common.polling import wait_until
from services.common.settings import load_settings
from storage import repo
from storage.db import init_db, session_factory
from storage.recorder import Recorder
from tests.conftest import service_nodes

pytestmark = pytest.mark.integration
SID = "s-gap"
EPISODES = 40
GRID = """
name: grid
title: gridworld
task: gridworld
gridworld: {layout: default, episodes: 40}
advice: {episodes: 0}
feedback_after_episode: false
may_reject_advice: false
instructions: reach the goal
"""


@pytest.fixture
def stack(router: zenoh.Session, endpoint: str, tmp_path: Path) -> Iterator[dict[str, Any]]:
    (tmp_path / "grid.yaml").write_text(GRID)
    settings = load_settings(connect=[endpoint], mode="client", protocol_dir=tmp_path,
                             robot_sim={"sim": "logic", "action_pace_s": 0})
    with service_nodes(settings, "learner", "robot_sim") as nodes:
        engine = init_db(f"sqlite:///{tmp_path / 'gap.db'}")
        factory = session_factory(engine)
        with factory() as db:
            p = repo.create_participant(db, code="GAP")
            repo.create_session(db, participant_id=p.id, protocol="grid", variant="t-sc",
                                session_id=SID)
        yield {"nodes": nodes, "factory": factory, "settings": settings}
    engine.dispose()


def test_sessions_pause_without_a_recorder_and_every_step_is_recorded(
        stack: dict[str, Any]) -> None:
    nodes, factory, settings = stack["nodes"], stack["factory"], stack["settings"]
    learner, robot = nodes["learner"], nodes["robot_sim"]
    z1 = bus.open_session(settings.zenoh)
    first = Recorder(z1, factory)
    wait_until(lambda: robot.recorder.alive and learner.recorder.alive, 10, "the recorder seen")
    with bus.open_session(settings.zenoh) as control:
        bus.wait_matched(control, f"lunaa/v1/{SID}/control")
        bus.send(control, Control(session_id=SID, command="start", protocol="grid"))
        wait_until(lambda: first.committed >= 20, 30, "the first steps recorded")
        first._token.undeclare()  # the recorder goes: its token first, as close() does
        wait_until(lambda: SID in robot.held_for_recorder and SID in learner.held_for_recorder,
                   10, "the session held by both services")
        with robot.lock:
            rs = robot.sessions[SID]
            assert rs.paused and not rs.finished
            held_at = (rs.episode, rs.step)
        first.close()
        z1.close()
        with robot.lock:  # nothing is played while no recorder is alive
            assert (robot.sessions[SID].episode, robot.sessions[SID].step) == held_at
        with bus.open_session(settings.zenoh) as z2:
            second = Recorder(z2, factory)
            wait_until(lambda: SID not in robot.held_for_recorder, 10, "the session resumed")
            wait_until(lambda: robot.sessions[SID].finished, 60, "the session to finish")
            assert second.flush(10)
            second.close()
    with factory() as db:
        events = [(e.topic, e.payload) for e in repo.list_events(db, session_id=SID)]
    transitions = [(p["episode"], p["step"]) for t, p in events if t == "transition"]
    actions = {(p["episode"], p["step"]) for t, p in events if t == "action"}
    states = {(p["episode"], p["step"]) for t, p in events if t == "state"}
    assert [e for e, _ in transitions].count(0) > 0 and transitions[-1][0] == EPISODES - 1
    for episode in range(EPISODES):  # every step of every episode: no gap while it was gone
        steps = [s for e, s in transitions if e == episode]
        assert steps == list(range(len(steps))), (episode, steps)
    assert set(transitions) <= actions and set(transitions) <= states
    assert held_at in states  # the step the recorder missed is in the record after all


def test_a_session_is_held_while_too_much_waits_for_the_recorders_ack(
        stack: dict[str, Any], tmp_path: Path) -> None:
    """A recorder alive but not committing (its database locked, as a stalled disk would): the
    services keep at most a few hundred unacknowledged messages of a session, then hold it; once
    the commits and their acks come, the session goes on, and the hold is recorded."""
    import sqlite3

    from services.common.outbox import OUTBOX_BOUND, UNACKNOWLEDGED

    nodes, factory, settings = stack["nodes"], stack["factory"], stack["settings"]
    learner, robot = nodes["learner"], nodes["robot_sim"]
    with bus.open_session(settings.zenoh) as z, bus.open_session(settings.zenoh) as control:
        rec = Recorder(z, factory)
        wait_until(lambda: robot.recorder.alive and learner.recorder.alive, 10,
                   "the recorder seen")
        bus.wait_matched(control, f"lunaa/v1/{SID}/control")
        lock = sqlite3.connect(tmp_path / "gap.db", isolation_level=None)
        lock.execute("BEGIN EXCLUSIVE")  # the recorder receives but cannot commit
        try:
            bus.send(control, Control(session_id=SID, command="start", protocol="grid"))
            wait_until(lambda: any(h.reason == UNACKNOWLEDGED
                                   for n in (robot, learner)
                                   for s, h in list(n.held_for_recorder.items()) if s == SID),
                       30, "a service to hold the session on its unacknowledged messages")
            kept = max(robot.pubs.pending(SID), learner.pubs.pending(SID))
            assert OUTBOX_BOUND < kept < 2 * OUTBOX_BOUND, kept  # bounded: nothing piles up
            with robot.lock:
                held_at = (robot.sessions[SID].episode, robot.sessions[SID].step)
        finally:
            lock.execute("ROLLBACK")
            lock.close()
        wait_until(lambda: robot.sessions[SID].finished, 60, "the session to finish")
        wait_until(lambda: robot.pubs.pending(SID) == 0 and learner.pubs.pending(SID) == 0, 20,
                   "everything acknowledged")
        assert rec.flush(10)
        rec.close()
    with factory() as db:
        events = [(e.topic, e.payload) for e in repo.list_events(db, session_id=SID)]
    holds = [p for t, p in events if t == "hold"]
    assert any(h["reason"] == UNACKNOWLEDGED for h in holds), holds
    states = {(p["episode"], p["step"]) for t, p in events if t == "state"}
    assert held_at in states
    transitions = [(p["episode"], p["step"]) for t, p in events if t == "transition"]
    assert len(transitions) == len(set(transitions)) and transitions[-1][0] == EPISODES - 1
