"""The simulated teacher of Sec. IV-A: where it is wrong, how, and its behavioural certainty."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from services.robot_sim.gridworld import Action, GridWorldEnv, optimal_actions
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

ENV = GridWorldEnv()
P = ENV.layout.unreliable_state
OPTIMAL = optimal_actions(ENV.tables)
N = 20_000


def teacher(kind: str, **kw: object) -> SimulatedTeacher:
    return SimulatedTeacher.for_tables(ENV.tables, P, kind, **kw)  # type: ignore[arg-type]


def draws(t: SimulatedTeacher, s: int, n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    u = np.random.default_rng(seed).random((n, 3))
    advice = [t.advise(s, *row) for row in u]
    return np.array([a.action for a in advice]), np.array([a.b_i for a in advice])


@pytest.mark.parametrize("kind", list(AdviceKind))
def test_correct_everywhere_but_p(kind: AdviceKind) -> None:
    t = teacher(kind)
    rng = np.random.default_rng(1)
    for s in ENV.tables.start_states:
        if s == P:
            continue
        actions = {t.advise(int(s), *rng.random(3)).action for _ in range(30)}
        assert len(actions) == 1  # correct advice is consistent: one fixed optimal action
        (a,) = actions
        assert a in OPTIMAL[s] and a == OPTIMAL[s][0]
        assert t.advise(int(s), *rng.random(3)).correct


def test_correct_kind_is_correct_at_p_too() -> None:
    t = teacher("correct")
    for row in np.random.default_rng(2).random((200, 3)):
        advice = t.advise(P, *row)
        assert advice.action == Action.RIGHT and advice.correct


def test_inconsistent_is_uniform_among_non_optimal_actions() -> None:
    t = teacher("inconsistent")
    assert sorted(t.wrong_actions.tolist()) == [Action.UP, Action.DOWN, Action.LEFT]
    actions, _ = draws(t, P)
    counts = np.bincount(actions, minlength=4)
    assert counts[Action.RIGHT] == 0
    observed = counts[[Action.UP, Action.DOWN, Action.LEFT]]
    assert stats.chisquare(observed).pvalue > 1e-3  # consistent with uniform
    assert np.all(np.abs(observed / N - 1 / 3) < 0.02)
    assert all(not t.advise(P, *row).correct for row in np.random.default_rng(3).random((50, 3)))


def test_inconsistent_choice_is_a_deterministic_function_of_u_wrong() -> None:
    t = teacher("inconsistent")
    grid = (np.arange(300) + 0.5) / 300
    picks = [t.advise(P, x, 0.5, 0.5).action for x in grid]
    assert np.bincount(picks, minlength=4)[[0, 1, 2]].tolist() == [100, 100, 100]
    assert t.advise(P, 0.3, 0.1, 0.2) == t.advise(P, 0.3, 0.1, 0.2)


@pytest.mark.parametrize(("wrong", "expected"), [(None, Action.UP), (Action.DOWN, Action.DOWN),
                                                 (Action.LEFT, Action.LEFT)])
def test_consistent_is_one_fixed_wrong_action(wrong: Action | None, expected: Action) -> None:
    t = teacher("consistent") if wrong is None else teacher("consistent", wrong_action=wrong)
    actions, _ = draws(t, P, n=2000)
    assert set(actions.tolist()) == {expected}
    assert not t.advise(P, 0.9, 0.9, 0.9).correct


def test_wrong_action_optimal_at_p_is_refused() -> None:
    with pytest.raises(ValueError, match=r"wrong action 'right' is optimal at P \(optimal there: "
                                         r"right\); pick another"):
        teacher("consistent", wrong_action=Action.RIGHT)
    teacher("inconsistent", wrong_action=Action.RIGHT)  # only consistent advice uses it


@pytest.mark.parametrize("bad", [-1, 4, 7])
def test_wrong_action_outside_the_action_set_is_refused(bad: int) -> None:
    with pytest.raises(ValueError, match="not an action"):
        teacher("consistent", wrong_action=bad)


@pytest.mark.parametrize("bad", [{"p_uncertain_correct": -0.1}, {"p_certain_incorrect": 1.5}])
def test_bad_probabilities_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="outside"):
        teacher("inconsistent", **bad)


def test_unknown_kind_is_refused() -> None:
    with pytest.raises(ValueError):
        teacher("sometimes")


def test_b_i_ranges() -> None:
    t = teacher("inconsistent")
    for s in (0, P):
        for row in np.random.default_rng(4).random((2000, 3)):
            b_i = t.advise(s, *row).b_i
            assert 0.0 <= b_i < 0.2 or 0.8 <= b_i <= 1.0
    assert t.advise(0, 0.5, 0.5, 0.0).b_i == pytest.approx(0.8)  # certain correct, bottom
    assert t.advise(0, 0.5, 0.01, 0.5).b_i == pytest.approx(0.1)  # false negative
    assert t.advise(P, 0.5, 0.01, 0.5).b_i == pytest.approx(0.9)  # false positive
    assert t.advise(P, 0.5, 0.5, 0.999).b_i == pytest.approx(0.1998)


@pytest.mark.parametrize(("p_fn", "p_fp"), [(0.05, 0.05), (0.3, 0.5), (0.0, 1.0)])
def test_false_negative_and_positive_rates(p_fn: float, p_fp: float) -> None:
    t = teacher("inconsistent", p_uncertain_correct=p_fn, p_certain_incorrect=p_fp)
    _, b_correct = draws(t, 0, seed=5)
    _, b_wrong = draws(t, P, seed=6)
    # Binomial standard deviation is at most 0.0036 for N = 20000; 0.015 is > 4 of them.
    assert np.mean(b_correct < 0.5) == pytest.approx(p_fn, abs=0.015)
    assert np.mean(b_wrong >= 0.5) == pytest.approx(p_fp, abs=0.015)
    # Within each band b_i is uniform: U[0.8, 1.0] for certain, U[0, 0.2] for uncertain.
    for b in (b_correct, b_wrong):
        certain, uncertain = b[b >= 0.5], b[b < 0.5]
        if len(certain) > 500:
            assert stats.kstest(certain, stats.uniform(0.8, 0.2).cdf).pvalue > 1e-3
        if len(uncertain) > 500:
            assert stats.kstest(uncertain, stats.uniform(0.0, 0.2).cdf).pvalue > 1e-3


def test_teacher_on_a_layout_with_several_optimal_actions_at_p() -> None:
    from services.robot_sim.gridworld import Layout

    env = GridWorldEnv(Layout.parse("..G\n.P.\n..."))  # P at the centre: up and right tie
    opt = optimal_actions(env.tables)
    p = env.layout.unreliable_state
    assert set(opt[p]) == {Action.UP, Action.RIGHT}
    t = SimulatedTeacher.for_tables(env.tables, p, "inconsistent")
    assert sorted(t.wrong_actions.tolist()) == [Action.DOWN, Action.LEFT]
    with pytest.raises(ValueError, match="optimal there: up, right"):
        SimulatedTeacher.for_tables(env.tables, p, "consistent", wrong_action=Action.UP)
