"""Replay core: extraction and the matching rule from recorded messages, and the vectorised
engine's replay path (per-episode MDPs, recorded advice) equal to LunaaAgent in a plain loop."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner import engine
from services.learner.reference import RunSpec
from services.protocols import load_protocol
from services.replay import replay
from services.replay.replay import CorruptSession

from .conftest import colour_prior, play_session

SPEC = RunSpec(episodes=20, advice_episodes=8, eval_runs=7)
SC = {"e_start": 3.0, "slope": 0.1}


def _events(msgs):
    return [(i + 1, topic, payload) for i, (topic, payload) in enumerate(msgs)]


def _record(protocol_name: str, sid: str, seed: int, **play):
    protocol = load_protocol(protocol_name)
    msgs = play_session(protocol, sid, colour_prior(protocol, play.pop("p_prior", 0.8)),
                        seed=seed, **play)
    return protocol, replay.extract_session(sid, "P01", protocol, _events(msgs))


def _engine_vs_reference(protocol, records, variant, spec, n_seeds=3, **sc):
    config = replay.replay_config(variant, protocol, **sc)
    env = replay.sorting_env(protocol)
    objects = replay.episode_objects(protocol, spec.episodes)
    tables = replay.episode_tables(env, objects)
    advice = replay.advice_table(records, len(env.state_names), spec.advice_episodes, n_seeds)
    seeds = [replay.seed_sequence(5, r.session_id, k) for r in records for k in range(n_seeds)]
    fast = engine.run_replay(config, tables, tables, advice, spec, seeds).curves
    ref = np.stack([replay.replay_reference(config, r, protocol, spec,
                                            replay.seed_sequence(5, r.session_id, k))
                    for r in records for k in range(n_seeds)])
    return fast, ref, advice


@pytest.mark.parametrize("variant", ["policy", "t-sc", "lunaa-cr", "lunaa-bcr", "lunaa-b",
                                     "advice-module"])
def test_engine_replay_equals_the_agent_loop_on_ex1a(variant: str) -> None:
    protocol, r1 = _record("ex1a", "s-one", 1)
    _, r2 = _record("ex1a", "s-two", 2, certainty=False)
    fast, ref, _ = _engine_vs_reference(protocol, [r1, r2], variant, SPEC, **SC)
    np.testing.assert_array_equal(fast, ref)


@pytest.mark.parametrize("variant", ["lunaa-bcr", "t-sc"])
def test_engine_replay_equals_the_agent_loop_with_rejection_and_revisits(variant: str) -> None:
    """Ex.2: three boxes, advice in every episode, the robot may reject, so states are
    visited more than once an episode (k-th visit -> k-th advice, the last one repeated)."""
    protocol, r1 = _record("ex2", "s-ex2", 3, p_prior=0.5)
    assert protocol.may_reject_advice
    spec = RunSpec(episodes=22, advice_episodes=22, eval_runs=5, eval_explore=True)
    fast, ref, advice = _engine_vs_reference(protocol, [r1], variant, spec, n_seeds=4, **SC)
    np.testing.assert_array_equal(fast, ref)
    assert advice.count.max() >= 2, "the recorded session has no repeated visits"
    assert not np.array_equal(fast[0], fast[1])


def test_extraction_matches_requests_certainty_and_rt() -> None:
    protocol, rec = _record("ex1a", "s-x", 4, p_prior=1.0)
    assert rec.episodes_done == 20
    # Advice in the 8 advice episodes only, every one followed (Ex.1 does not reject):
    # 4 steps per episode (go to object, grasp, go to box, drop).
    assert {a.episode for a in rec.advice} == set(range(8))
    assert len(rec.advice) == 32
    assert {a.b_source for a in rec.advice} == {"certainty"}
    # The colour prior is wrong for orange HIGH and blue LOW objects: half the sorting advice.
    sorting = [a for a in rec.advice if a.state_id >= 4]
    assert len(sorting) == 16 and sum(not a.correct for a in sorting) == 8
    assert all(a.correct for a in rec.advice if a.state_id < 4)
    _, no_cert = _record("ex1a", "s-y", 4, p_prior=1.0, certainty=False)
    assert {a.b_source for a in no_cert.advice} == {"rt"}
    slow = [a for a in no_cert.advice if a.response_time_ms > 1800.0]
    assert slow and all(a.b_i < 1.0 for a in slow)
    _, faces = _record("ex1a", "s-z", 4, p_prior=1.0, certainty=False, faces=True)
    assert {a.b_source for a in faces.advice} == {"fused"}


def test_matching_rule_lookup() -> None:
    _, rec = _record("ex2", "s-m", 3, p_prior=0.5)
    by = {}
    for a in rec.advice:
        by.setdefault((a.episode, a.state_id), []).append(a)
    (e, s), many = next((k, v) for k, v in by.items() if len(v) >= 2)
    assert replay.recorded_advice(rec, e, s, 0) == (many[0].action, many[0].b_i)
    assert replay.recorded_advice(rec, e, s, 1) == (many[1].action, many[1].b_i)
    assert replay.recorded_advice(rec, e, s, 99) == (many[-1].action, many[-1].b_i)
    visited = {k for k in by}
    missing = next((e2, s2) for e2 in range(3) for s2 in range(15) if (e2, s2) not in visited)
    assert replay.recorded_advice(rec, *missing, 0) is None


def test_corrupt_and_partial_sessions_are_refused() -> None:
    protocol = load_protocol("ex1a")
    msgs = play_session(protocol, "s-c", colour_prior(protocol), seed=1)
    bad = list(msgs)
    i = next(k for k, (t, _) in enumerate(bad) if t == "advice")
    bad[i] = ("advice", {**bad[i][1], "action": "left"})
    with pytest.raises(CorruptSession, match="advice"):
        replay.extract_session("s-c", "P01", protocol, _events(bad))
    orphan = [m for m in msgs if m[0] != "advice_request"]
    with pytest.raises(CorruptSession, match="unknown request"):
        replay.extract_session("s-c", "P01", protocol, _events(orphan))
    impossible = list(msgs)
    impossible[i] = ("advice", {**msgs[i][1], "action": 2})  # DROP with an empty gripper
    with pytest.raises(CorruptSession, match="not possible"):
        replay.extract_session("s-c", "P01", protocol, _events(impossible))
    short = play_session(protocol, "s-p", colour_prior(protocol), seed=1, stop_after=3)
    rec = replay.extract_session("s-p", "P01", protocol, _events(short))
    assert rec.episodes_done == 3
    with pytest.raises(CorruptSession, match="partial"):
        replay.check_complete(rec, 8)
    replay.check_complete(replay.extract_session("s-c", "P01", protocol, _events(msgs)), 8)


def test_a_session_is_replayed_on_the_objects_it_sorted() -> None:
    """A session that sorted the objects in another order is replayed (and evaluated) on its
    own sequence; run_unit (the batch's path) equals the reference loop on it."""
    protocol = load_protocol("ex1a")
    plan = [o.name for o in replay.episode_objects(protocol)]
    order = plan[::-1]
    msgs = play_session(protocol, "s-rev", colour_prior(protocol, 0.8), seed=6, objects=order)
    rec = replay.extract_session("s-rev", "P09", protocol, _events(msgs))
    assert list(rec.objects) == order
    assert replay.object_sequence(rec, protocol, 22) == (*order, *plan[:2])
    spec = RunSpec(episodes=20, advice_episodes=8, eval_runs=6)
    config = replay.replay_config("lunaa-cr", protocol, **SC)
    unit = replay.ReplayUnit("lunaa-cr", config, protocol, (rec,), ((0, 0), (0, 3)), spec, 9)
    _, curves = replay.run_unit(unit)
    for row, k in zip(curves, (0, 3), strict=True):
        ref = replay.replay_reference(config, rec, protocol, spec,
                                      replay.seed_sequence(9, "s-rev", k))
        np.testing.assert_array_equal(row, ref)
    forward = replay.extract_session("s-fwd", "P10", protocol, _events(
        play_session(protocol, "s-fwd", colour_prior(protocol, 0.8), seed=6)))
    assert replay.object_sequence(forward, protocol, 20) == tuple(plan)
    bad = [(t, {**p, "object_id": "red-9"} if t == "state" else p) for t, p in msgs]
    with pytest.raises(CorruptSession, match="red-9"):
        replay.extract_session("s-rev", "P09", protocol, _events(bad))
