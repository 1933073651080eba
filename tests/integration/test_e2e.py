"""End to end over real Zenoh: scripted advisor, learner, robot_sim, cue_fusion; Ex.1A and Ex.2."""

from __future__ import annotations

import itertools

import pytest
import zenoh

from services.common import bus
from services.common.keys import build_tables_key, new_session_id
from services.common.messages import (
    Action,
    AdviceRequest,
    Certainty,
    Episode,
    State,
    TablesReply,
    Transition,
    Trust,
)
from services.common.polling import wait_until
from services.protocols import Protocol, load_protocol

from .conftest import Advisor, Lab, Recorder

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SERVICES = ("learner", "robot_sim", "cue_fusion")
RT_STRUCTURE_MS = 900.0
"""Response time of task-structure advice (GO-TO-OBJECT, GRASP): below RT_min, rt = 1."""
RT_SORTING_MS = 3200.0
"""Response time of sorting advice (which box, DROP): rt of Eq. (4) about 0.48."""


class ColourPrior:
    """Ex.1's participant: structure advice right, the box whose label has the object's colour."""

    def __init__(self, protocol: Protocol) -> None:
        self.protocol = protocol
        self.wrong: set[int] = set()
        """States where this advisor gave wrong advice."""
        self.right: set[int] = set()
        self.sorting_states: set[int] = set()
        self.structure_states: set[int] = set()

    def box_for_colour(self, colour: str) -> int:
        return next(b.id for b in self.protocol.boxes
                    if colour.lower() in (b.label.lower(), (b.colour or "").lower()))

    def __call__(self, state: State, req: AdviceRequest) -> tuple[int, float]:
        ids = dict(zip(req.option_names, req.options, strict=True))
        weight, pos = (state.state_name or "").split("/")
        if weight == "EMPTY":
            self.structure_states.add(state.state_id)
            self.right.add(state.state_id)
            return ids["GRASP" if pos == "AT-OBJECT" else "GO-TO-OBJECT"], RT_STRUCTURE_MS
        self.sorting_states.add(state.state_id)
        assert state.object_id is not None
        box = self.box_for_colour(self.protocol.object(state.object_id).colour)
        want = "DROP" if pos == f"AT-BOX-{box}" else f"GO-TO-BOX-{box}"
        right = box == self.protocol.correct_box_for(state.object_id)
        (self.right if right else self.wrong).add(state.state_id)
        return ids[want], RT_SORTING_MS


class Inconsistent:
    """Ex.2-like unreliable advisor: structure right, sorting boxes taken in turn (often wrong)."""

    def __init__(self) -> None:
        self.turn = itertools.count()

    def __call__(self, state: State, req: AdviceRequest) -> tuple[int, float]:
        ids = dict(zip(req.option_names, req.options, strict=True))
        weight, pos = (state.state_name or "").split("/")
        if weight == "EMPTY":
            return ids["GRASP" if pos == "AT-OBJECT" else "GO-TO-OBJECT"], RT_STRUCTURE_MS
        boxes = sorted(n for n in ids if n.startswith("GO-TO-BOX-"))
        if "DROP" in ids and next(self.turn) % 2 == 0:
            return ids["DROP"], RT_SORTING_MS
        return ids[boxes[next(self.turn) % len(boxes)]], RT_SORTING_MS


def _stack(lab: Lab, sim: str) -> zenoh.Session:
    lab.env["LUNAA__ROBOT_SIM__CAMERA"] = "false" if sim == "logic" else "true"
    lab.env.update({"LUNAA__ROBOT_SIM__CAMERA_WIDTH": "320",  # a quarter of the render cost
                    "LUNAA__ROBOT_SIM__CAMERA_HEIGHT": "240",
                    "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0", "LUNAA__ROBOT_SIM__MOTION_FRAMES": "0"})
    procs = {name: lab.service(name, *(["--sim", sim] if name == "robot_sim" else []))
             for name in SERVICES}
    z = lab.client()
    lab.wait_alive(z, *SERVICES)
    # the learner must know cue_fusion is there before the session starts
    learner = procs["learner"]
    wait_until(lambda: "cue_fusion available" in learner.log(), 20, interval=0.05,
               what="the learner seeing cue_fusion")
    return z


def _no_rejects(lab: Lab) -> None:
    for p in lab.procs:
        assert "rejected a message" not in p.log(), f"{p.name}:\n{p.log()[-3000:]}"
        assert "Traceback" not in p.log(), f"{p.name}:\n{p.log()[-3000:]}"


def _run_ex1a(lab: Lab, sim: str, variant: str,
              timeout: float) -> tuple[Recorder, ColourPrior, Advisor, TablesReply]:
    protocol = load_protocol("ex1a")
    z = _stack(lab, sim)
    sid = new_session_id("e2e")
    rec = lab.recorder(z, sid)
    prior = ColourPrior(protocol)
    advisor = lab.advisor(z, sid, prior)
    lab.control(z, sid, "start", protocol="ex1a", variant=variant, seed=3)
    n = protocol.n_episodes
    # The learner's last trust table and robot_sim's last episode come from two publishers,
    # and Zenoh orders per publisher only: wait for both.
    rec.wait(lambda r: len(r.of("trust")) >= n and len(r.of("episode")) >= n, timeout,
             f"{n} trust tables (got {len(rec.of('trust'))}, {len(rec.of('episode'))} episodes)")
    tables = bus.query(z, build_tables_key(sid), timeout_s=5.0)
    assert len(tables) == 1 and isinstance(tables[0], TablesReply), tables
    return rec, prior, advisor, tables[0]


def _check_session(rec: Recorder, prior: ColourPrior, advisor: Advisor, tables: TablesReply,
                   b_source: str | None) -> None:
    protocol = prior.protocol
    advice_episodes = protocol.advice.episodes
    assert advice_episodes == 8
    requests = {m.request_id: m for m in rec.of("advice_request")}
    actions: list[Action] = rec.of("action")
    certainties = {m.request_id: m for m in rec.of("certainty") if isinstance(m, Certainty)}
    given = {a.request_id: (s, a) for s, _, a in advisor.given}
    n = protocol.n_episodes

    # the whole protocol was played, one object per episode, and ended
    episodes: list[Episode] = rec.of("episode")
    assert [e.episode for e in episodes] == list(range(n))
    transitions: list[Transition] = rec.of("transition")
    assert len(transitions) == len(actions)
    # every decision answers the state it was made in, every request is answered exactly once
    states = {(s.episode, s.step): s for s in rec.of("state")}
    for a in actions:
        assert states[(a.episode, a.step)].state_id == a.state_id
    answered = [a.request_id for a in actions if a.request_id is not None]
    assert len(answered) == len(set(answered))
    assert set(answered) == set(requests) == set(given)
    for a in actions:
        if a.episode < advice_episodes:
            assert a.request_id is not None, a
            _, advice = given[a.request_id]
            assert a.source == "advice" and a.action == advice.action == a.advised_action
            assert not a.rejected and not a.advice_timed_out
            # lunaa-cr does not wait for certainty, but takes one that is already there
            assert a.b_i_source in ((b_source,) if b_source else ("default", "cue_fusion")), a
            if a.b_i_source == "cue_fusion":
                assert a.b_i == pytest.approx(certainties[a.request_id].b_i)
        else:
            assert a.request_id is None and a.source in ("policy", "advice_module"), a
    # the advice phase asked at every step of its episodes and nowhere else
    assert {r.episode for r in requests.values()} == set(range(min(advice_episodes, n)))

    # a trust table after every episode; the tables query agrees with the last one
    trusts: list[Trust] = rec.of("trust")
    assert [t.episode for t in trusts] == list(range(n))
    last = trusts[-1].trust
    assert tables.trust == pytest.approx(last, nan_ok=True)
    n_states = len(tables.q)
    assert n_states == len(tables.h) == len(tables.trust) and n_states >= 12
    for s in prior.structure_states:
        assert max(tables.h[s]) > 0, "advised states have an advice module entry"

    # The algorithm: sorting states where the colour prior advised wrongly end with lower
    # trust than the task-structure states whose advice was always right.
    assert prior.wrong, "the protocol's colours must mislead the colour prior somewhere"
    assert prior.right & prior.sorting_states, "... and be right somewhere (partially wrong)"
    wrong_trust = [last[s] for s in prior.wrong]
    structure_trust = [last[s] for s in prior.structure_states]
    assert None not in wrong_trust and None not in structure_trust
    assert max(wrong_trust) < min(structure_trust), (wrong_trust, structure_trust)


def test_ex1a_session_logic_sim_lunaa_bcr(lab: Lab, router: zenoh.Session) -> None:
    rec, prior, advisor, tables = _run_ex1a(lab, "logic", "lunaa-bcr", 60)
    _check_session(rec, prior, advisor, tables, "cue_fusion")
    # cue_fusion's certainty follows the response time: sorting advice is less certain
    cert = {m.request_id: m for m in rec.of("certainty")}
    by_kind: dict[bool, list[float]] = {True: [], False: []}
    for state, _, advice in advisor.given:
        by_kind[state.state_id in prior.sorting_states].append(cert[advice.request_id].b_i)
        assert cert[advice.request_id].pool == "rt_only"
    assert max(by_kind[True]) < min(by_kind[False]) == 1.0
    _no_rejects(lab)


def test_ex1a_session_pybullet_lunaa_cr(lab: Lab, router: zenoh.Session) -> None:
    rec, prior, advisor, tables = _run_ex1a(lab, "pybullet", "lunaa-cr", 150)
    # lunaa-cr does not wait for certainty (no b indicator): usually b_i = 1 by default
    _check_session(rec, prior, advisor, tables, None)
    # the physics sensed the weight on every successful grasp and camera frames were sent
    grasps = [t for t in rec.of("transition") if t.sensed_weight is not None]
    assert grasps and all(t.sensed_weight in ("HIGH", "LOW") for t in grasps)
    assert rec.of("camera"), "pybullet camera frames after the actions"
    _no_rejects(lab)


def test_ex2_session_rejects_inconsistent_wrong_advice(lab: Lab, router: zenoh.Session) -> None:
    assert load_protocol("ex2").may_reject_advice
    z = _stack(lab, "logic")
    sid = new_session_id("e2e2")
    rec = lab.recorder(z, sid)
    lab.advisor(z, sid, Inconsistent())
    lab.control(z, sid, "start", protocol="ex2", variant="lunaa-bcr", seed=1)
    rejected = rec.wait(lambda r: [a for a in r.of("action") if a.rejected], 60,
                        "a rejected advice")
    lab.control(z, sid, "stop")
    a: Action = rejected[0]
    assert a.advised_action is not None and a.p_reject is not None and a.p_reject > 0
    assert a.request_id is not None
    assert a.source == "policy"
    assert a.t_h is not None and a.t_h < 1.0
    # only sorting advice was ever rejected: structure advice is consistent and right
    states = {(s.episode, s.step): s for s in rec.of("state")}
    for r in rec.of("action"):
        if r.rejected:
            assert not (states[(r.episode, r.step)].state_name or "").startswith("EMPTY/")
