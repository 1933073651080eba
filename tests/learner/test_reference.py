"""The reference loop (Algorithm 1 on the gridworld) on small budgets: seeds, shapes, learning."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from services.learner.config import variant_config
from services.learner.reference import RunSpec, run_experiment, run_experiments
from services.robot_sim.gridworld import GridWorldEnv
from services.robot_sim.teacher import SimulatedTeacher

ENV = GridWorldEnv()
TEACHERS = {kind: SimulatedTeacher.for_tables(ENV.tables, ENV.layout.unreliable_state, kind)
            for kind in ("correct", "inconsistent", "consistent")}
SMALL = RunSpec(episodes=12, advice_episodes=6, eval_runs=4)
MIN_RETURN, MAX_RETURN = -114.0, 100.0  # 14 steps then fire; goal in one step


def curves(variant: str, kind: str = "correct", spec: RunSpec = SMALL, seed: int = 0,
           n: int = 3, **kw: object) -> np.ndarray:
    return run_experiments(variant_config(variant, **kw), ENV, TEACHERS[kind], spec,  # type: ignore[arg-type]
                           seed, n)


@pytest.mark.parametrize("variant", ["policy", "advice-module", "lunaa-bcr"])
def test_same_seed_same_curves_other_seed_other_curves(variant: str) -> None:
    a = curves(variant, "inconsistent", seed=11)
    b = curves(variant, "inconsistent", seed=11)
    c = curves(variant, "inconsistent", seed=12)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a[0], a[1])  # experiments draw from different child seeds


def test_curve_shape_and_range() -> None:
    c = curves("lunaa-cr", "consistent", n=4)
    assert c.shape == (4, SMALL.episodes) and c.dtype == np.float64
    assert np.all(np.isfinite(c))
    assert np.all((c >= MIN_RETURN) & (c <= MAX_RETURN))


def test_experiment_k_does_not_depend_on_how_many_are_run() -> None:
    few, more = curves("t-sc", n=2, seed=5), curves("t-sc", n=4, seed=5)
    assert np.array_equal(few, more[:2])
    child = np.random.SeedSequence(5).spawn(4)[3]
    single = run_experiment(variant_config("t-sc"), ENV, TEACHERS["correct"], SMALL,
                            np.random.default_rng(child))
    assert np.array_equal(single, more[3])


def test_without_advice_episodes_every_variant_is_policy_only() -> None:
    # No advice -> H stays 0 -> Eq. (13) falls back to the Q policy, on the same random draws.
    spec = RunSpec(episodes=10, advice_episodes=0, eval_runs=3)
    policy = curves("policy", spec=spec, seed=9)
    for variant in ("advice-module", "t-sc", "lunaa-bcr"):
        assert np.array_equal(curves(variant, "inconsistent", spec=spec, seed=9), policy)


def test_policy_only_ignores_the_teacher() -> None:
    assert np.array_equal(curves("policy", "correct", seed=3), curves("policy", "consistent",
                                                                      seed=3))


def test_consistency_alone_changes_nothing_when_advice_is_correct() -> None:
    # The simulated teacher's correct advice is one fixed action per state, so c = 1 and
    # LUNAA-C's trust equals T-SC's full trust: identical curves on identical draws.
    kw = {"e_start": 3.0, "slope": 0.2}
    assert np.array_equal(curves("lunaa-c", seed=4, **kw), curves("t-sc", seed=4, **kw))
    # Under inconsistent advice c < 1 at P changes the evaluation runs that pass P (training
    # follows all advice either way, so only the curves after the first visits to P differ).
    spec = RunSpec(episodes=24, advice_episodes=20, eval_runs=4)
    kw = {"e_start": 30.0, "slope": 0.2}
    assert not np.array_equal(curves("lunaa-c", "inconsistent", spec, 0, 6, **kw),
                              curves("t-sc", "inconsistent", spec, 0, 6, **kw))


def test_rejection_and_exploring_evaluation_run() -> None:
    spec = RunSpec(episodes=8, advice_episodes=8, eval_runs=3, eval_explore=True)
    off = curves("lunaa-bcr", "inconsistent", spec=spec, seed=2, e_start=0.0, slope=0.1)
    on = curves("lunaa-bcr", "inconsistent", spec=spec, seed=2, e_start=0.0, slope=0.1,
                reject_advice=True)
    assert on.shape == off.shape and np.all((on >= MIN_RETURN) & (on <= MAX_RETURN))
    assert not np.array_equal(on, off)


# --- learning, with statistical margins over 20 experiments --------------------------------------
def test_correct_advice_module_beats_policy_only_early() -> None:
    spec = RunSpec(episodes=10, advice_episodes=20, eval_runs=10)
    advice = curves("advice-module", "correct", spec=spec, seed=21, n=20).mean(axis=1)
    policy = curves("policy", "correct", spec=spec, seed=21, n=20).mean(axis=1)
    assert advice.mean() - policy.mean() > 30.0  # about 60 points in practice
    assert stats.mannwhitneyu(advice, policy, alternative="greater").pvalue < 1e-3


def test_policy_only_eventually_learns() -> None:
    spec = RunSpec(episodes=80, advice_episodes=0, eval_runs=8)
    c = curves("policy", spec=spec, seed=22, n=20)
    early, late = c[:, :10].mean(axis=1), c[:, -10:].mean(axis=1)
    assert late.mean() - early.mean() > 40.0  # about 85 points in practice
    assert stats.wilcoxon(late, early, alternative="greater").pvalue < 1e-3
    assert late.mean() > 60.0


def test_wrong_advice_at_p_hurts_the_fully_trusting_advice_module() -> None:
    # Fig. 3b: after the advice stops, the advice module keeps following H, wrong at P.
    spec = RunSpec(episodes=30, advice_episodes=20, eval_runs=10)
    good = curves("advice-module", "correct", spec=spec, seed=23, n=20)[:, 20:].mean(axis=1)
    bad = curves("advice-module", "inconsistent", spec=spec, seed=23, n=20)[:, 20:].mean(axis=1)
    assert good.mean() - bad.mean() > 5.0  # about 13 points in practice
    assert stats.mannwhitneyu(good, bad, alternative="greater").pvalue < 1e-3
