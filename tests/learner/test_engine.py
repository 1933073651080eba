"""The vectorised engine gives the reference loop's curves on the same random draws."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.learner import engine, kernels, reference
from services.learner.advice_source import SimulatedAdvice
from services.learner.agent import LunaaAgent
from services.learner.config import variant_config
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import GridWorldEnv, Layout
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

VARIANTS = ["policy", "advice-module", "t-sc", "lunaa-c", "lunaa-r", "lunaa-b", "lunaa-cr",
            "lunaa-bcr"]
# Self-confidence that starts and saturates inside the short budget, so t_q matters.
SPEC = RunSpec(episodes=30, advice_episodes=12, eval_runs=5)
SC = {"e_start": 4.0, "slope": 0.1}
WALLED = "..#.G\n.F#..\n.P...\n....."


def _world(kind: str, layout: str | None = None) -> tuple[GridWorldEnv, SimulatedTeacher]:
    env = GridWorldEnv(Layout.parse(layout) if layout else None)
    return env, SimulatedTeacher.for_tables(env.tables, env.layout.unreliable_state, kind)


def _both(config, env, teacher, spec=SPEC, seed=7, n=4):
    ref = reference.run_experiments(config, env, teacher, spec, seed, n)
    fast = engine.run_experiments(config, env, teacher, spec, seed, n)
    assert fast.shape == ref.shape == (n, spec.episodes)
    return ref, fast


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("kind", ["inconsistent", "consistent"])
def test_engine_equals_reference(variant: str, kind: str) -> None:
    env, teacher = _world(kind)
    ref, fast = _both(variant_config(variant, **SC), env, teacher)
    np.testing.assert_array_equal(fast, ref)


@pytest.mark.parametrize("kind", ["inconsistent", "consistent", "correct"])
def test_engine_equals_reference_with_rejection(kind: str) -> None:
    env, teacher = _world(kind)
    ref, fast = _both(variant_config("lunaa-bcr", reject_advice=True, **SC), env, teacher)
    np.testing.assert_array_equal(fast, ref)


@pytest.mark.parametrize("variant", ["lunaa-bcr", "t-sc"])
def test_engine_equals_reference_on_walled_layout(variant: str) -> None:
    env, teacher = _world("inconsistent", WALLED)
    assert env.tables.next_state[12, 0] == 12  # the wall at (1, 2) blocks UP from (2, 2)
    assert env.tables.next_state[3, 2] == 3  # the wall at (0, 2) blocks LEFT from (0, 3)
    assert 2 not in env.tables.start_states
    ref, fast = _both(variant_config(variant, reject_advice=True, **SC), env, teacher)
    np.testing.assert_array_equal(fast, ref)


def test_engine_equals_reference_with_exploring_evaluation_and_short_history() -> None:
    env, teacher = _world("inconsistent")
    config = variant_config("lunaa-bcr", reject_advice=True, n_phi=3, **SC)
    spec = replace(SPEC, eval_explore=True, episodes=20)
    ref, fast = _both(config, env, teacher, spec, seed=11)
    np.testing.assert_array_equal(fast, ref)


def test_engine_equals_reference_with_fractional_rewards() -> None:
    """Non-integer rewards: the engine must then sum the returns in the reference's order."""
    env, teacher = _world("inconsistent")
    env.tables = replace(env.tables, reward=env.tables.reward * 0.37 + 0.011)
    config = variant_config("lunaa-bcr", reject_advice=True, **SC)
    ref, fast = _both(config, env, teacher, seed=5)
    np.testing.assert_array_equal(fast, ref)
    assert not np.allclose(ref, np.round(ref))


def test_curves_differ_between_variants_and_seeds() -> None:
    """Guards against an engine that ignores its inputs (the equality tests would still pass
    if both paths were broken the same way only by accident, not for constant curves)."""
    env, teacher = _world("inconsistent")
    a = engine.run_experiments(variant_config("policy", **SC), env, teacher, SPEC, 1, 4)
    b = engine.run_experiments(variant_config("lunaa-bcr", **SC), env, teacher, SPEC, 1, 4)
    c = engine.run_experiments(variant_config("lunaa-bcr", **SC), env, teacher, SPEC, 2, 4)
    assert not np.array_equal(a, b)
    assert not np.array_equal(b, c)
    assert np.all(a <= 100.0) and np.all(a >= -100.0)


def test_final_tables_match_a_reference_agent(monkeypatch: pytest.MonkeyPatch) -> None:
    """The engine's tables for experiment 0 equal the real LunaaAgent the reference loop drove
    (a subclass only records the agent the loop creates)."""
    env, teacher = _world("inconsistent")
    config = variant_config("lunaa-bcr", reject_advice=True, **SC)
    result = engine.run_engine(config, env, teacher, SPEC, 3, 2)
    rng = np.random.default_rng(np.random.SeedSequence(3).spawn(2)[0])
    agents: list[LunaaAgent] = []

    class Recorded(LunaaAgent):
        def __post_init__(self) -> None:
            super().__post_init__()
            agents.append(self)

    monkeypatch.setattr(reference, "LunaaAgent", Recorded)
    reference.run_experiment(config, env, teacher, SPEC, rng)
    agent, t = agents[0], result.tables
    np.testing.assert_array_equal(t.Q[0], agent.Q)
    np.testing.assert_array_equal(t.H[0], agent.H)
    np.testing.assert_array_equal(t.v[0], agent.v)
    np.testing.assert_array_equal(t.b[0], agent.b)
    np.testing.assert_array_equal(t.o[0], agent.o)
    np.testing.assert_array_equal(t.n_advised[0], agent.n_advised)
    for s, hist in enumerate(agent.history):
        n = int(t.history_len[0, s])
        assert n == len(hist)
        ring = t.history[0, s]
        stored = [int(ring[(int(t.history_pos[0, s]) - n + j) % len(ring)]) for j in range(n)]
        assert stored == list(hist)
    seen = {(int(s), int(a)): float(t.r_max[0, s, a]) for s, a in np.argwhere(t.r_max_seen[0])}
    assert seen == agent.r_max
    assert result.training_steps > 0 and result.eval_steps > 0


def test_kernel_advice_matches_teacher() -> None:
    """kernels.advice on a simulated source is SimulatedTeacher.advise, for every kind."""
    env, _ = _world("inconsistent")
    rng = np.random.default_rng(0)
    n_s = env.layout.n_cells
    for kind in AdviceKind:
        teacher = SimulatedTeacher.for_tables(env.tables, env.layout.unreliable_state, kind)
        adv = SimulatedAdvice(teacher).arrays(1, n_s)
        for j in range(300):
            s = env.layout.unreliable_state if j % 3 == 0 else int(rng.integers(0, n_s))
            u = rng.random(3)
            has, action, b_i = kernels.advice(adv, 0, 0, s, u[0], u[1], u[2])
            given = teacher.advise(s, u[0], u[1], u[2])
            assert has and (given.action, given.b_i) == (action, b_i)


def test_bad_budgets_are_rejected() -> None:
    env, teacher = _world("inconsistent")
    config = variant_config("t-sc")
    with pytest.raises(ValueError, match="n_experiments"):
        engine.run_experiments(config, env, teacher, SPEC, 0, 0)
    with pytest.raises(ValueError, match="eval_runs"):
        engine.run_experiments(config, env, teacher, replace(SPEC, eval_runs=0), 0, 2)
    empty = engine.run_experiments(config, env, teacher, replace(SPEC, episodes=0), 0, 2)
    assert empty.shape == (2, 0)


def test_recorded_advice_of_an_impossible_action_is_an_error() -> None:
    env, _ = _world("inconsistent")
    valid = env.tables.valid.copy()
    valid[:, 0] = False  # action 0 is possible nowhere, and every state is advised it
    tables = replace(env.tables, valid=valid)
    n_s = valid.shape[0]
    advice = engine.RecordedAdvice(np.zeros((1, 1, n_s, 1), dtype=np.int64),
                                   np.ones((1, 1, n_s, 1)), np.ones((1, 1, n_s), dtype=np.int64),
                                   np.zeros(1, dtype=np.int64))
    with pytest.raises(ValueError, match="advised action 0 is not possible in state"):
        engine.run_replay(variant_config("lunaa-bcr", **SC), [tables], [tables], advice, SPEC,
                          [np.random.SeedSequence(0)])
