"""Indicator equations (2)-(14) against hand-computed values, edge cases and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.learner.indicators import (
    EXCLUDED_AUS,
    advice_module_increment,
    behavioural_certainty_update,
    consistency,
    exploration_epsilon,
    facial_certainty,
    facial_dynamics,
    independent_opinion_pool,
    linear_opinion_pool,
    rejection_probability,
    response_time_certainty,
    retro_optimality,
    self_confidence,
    shared_control_beta,
    trust,
)

PROP = settings(max_examples=200, database=None, deadline=None, derandomize=True)
unit = st.floats(0.0, 1.0, allow_nan=False)
finite = st.floats(-1e6, 1e6, allow_nan=False)


# --- Eq. (2) consistency -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("history", "advised", "expected"),
    [
        ([], 0, 0.0),  # empty history: documented 0
        ([2], 2, 1.0),  # a single advice is fully consistent
        ([2], 1, 0.0),  # ... and any other action gets 0
        ([0, 1], 0, 0.0),  # half: (0.5 - 0.5)/0.5
        ([0, 0, 1], 0, (2 / 3 - 0.5) / 0.5),  # 1/3
        ([0, 0, 1], 1, 0.0),  # 1/3 - 0.5 < 0 -> clipped to 0
        ([3] * 7 + [0, 1, 2], 3, 0.4),  # 7/10: (0.7 - 0.5)/0.5
        ([3] * 10, 3, 1.0),
        ([0, 1, 2, 0, 1, 2, 0, 1, 2, 0], 0, 0.0),  # inconsistent wrong advice at P
    ],
)
def test_consistency_hand_values(history: list[int], advised: int, expected: float) -> None:
    assert consistency(history, advised) == pytest.approx(expected)


def test_consistency_accepts_any_hashable_actions() -> None:
    assert consistency(("up", "up", "up", "left"), "up") == pytest.approx(0.5)


@PROP
@given(st.lists(st.integers(0, 3), max_size=10), st.integers(0, 3))
def test_consistency_in_unit_interval_and_monotone(history: list[int], advised: int) -> None:
    c = consistency(history, advised)
    assert 0.0 <= c <= 1.0
    # Replacing any other advice by the advised action never lowers consistency.
    for i, a in enumerate(history):
        if a != advised:
            more = history[:i] + [advised] + history[i + 1:]
            assert consistency(more, advised) >= c
            break


# --- Eq. (3) retro-optimality --------------------------------------------------------------------
def test_retro_optimality_hand_values() -> None:
    r_max = {(11, 0): -100.0, (11, 3): 95.0, (10, 0): 50.0, (0, 3): 97.0}
    # (R - min) / (max - min) with min = -100, max = 97.
    assert retro_optimality(r_max, (11, 0)) == 0.0
    assert retro_optimality(r_max, (0, 3)) == 1.0
    assert retro_optimality(r_max, (11, 3)) == pytest.approx(195 / 197)
    assert retro_optimality(r_max, (10, 0)) == pytest.approx(150 / 197)


def test_retro_optimality_edge_cases() -> None:
    assert retro_optimality({}, (1, 2)) == 1.0  # nothing finished yet
    assert retro_optimality({(1, 2): -100.0}, (1, 2)) == 1.0  # single entry
    assert retro_optimality({(1, 2): 5.0, (3, 0): 5.0}, (3, 0)) == 1.0  # max == min
    assert retro_optimality({(1, 2): 5.0}, (9, 9)) == 1.0  # unknown key: no evidence against it


@PROP
@given(st.dictionaries(st.tuples(st.integers(0, 19), st.integers(0, 3)), finite, min_size=1,
                       max_size=20))
def test_retro_optimality_in_unit_interval_and_monotone(r_max: dict[tuple[int, int], float]
                                                        ) -> None:
    for key in r_max:
        assert 0.0 <= retro_optimality(r_max, key) <= 1.0
    ranked = sorted(r_max, key=r_max.__getitem__)
    values = [retro_optimality(r_max, k) for k in ranked]
    assert values == sorted(values)  # a higher R_max never gets a lower o


# --- Eq. (4) and (5): thresholded certainties -----------------------------------------------------
@pytest.mark.parametrize(
    ("rt", "expected"),
    [(500.0, 1.0), (1000.0, 1.0), (2000.0, 0.5), (2500.0, 0.25), (3000.0, 0.0), (9000.0, 0.0)],
)
def test_response_time_certainty_hand_values(rt: float, expected: float) -> None:
    assert response_time_certainty(rt, 1000.0, 3000.0) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("fb", "expected"), [(0.0, 1.0), (0.1, 1.0), (0.3, 0.5), (0.45, 0.125), (0.5, 0.0), (0.9, 0.0)]
)
def test_facial_certainty_hand_values(fb: float, expected: float) -> None:
    assert facial_certainty(fb, 0.1, 0.5) == pytest.approx(expected)


@pytest.mark.parametrize("fn", [response_time_certainty, facial_certainty])
def test_threshold_step_when_max_equals_min(fn) -> None:  # type: ignore[no-untyped-def]
    assert fn(0.2, 0.2, 0.2) == 1.0
    assert fn(0.1, 0.2, 0.2) == 1.0
    assert fn(0.2000001, 0.2, 0.2) == 0.0


def test_threshold_max_below_min_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"rt_max \(1000.0\) must not be below rt_min"):
        response_time_certainty(1500.0, 2000.0, 1000.0)
    with pytest.raises(ValueError, match=r"fb_max .* must not be below fb_min"):
        facial_certainty(0.3, 0.5, 0.1)


@PROP
@given(finite, finite, st.floats(0.0, 1e5, allow_nan=False), finite)
def test_thresholds_in_unit_interval_and_decreasing(x: float, lo: float, width: float,
                                                    dx: float) -> None:
    hi = lo + width
    for fn in (response_time_certainty, facial_certainty):
        v = fn(x, lo, hi)
        assert 0.0 <= v <= 1.0
        # A slower response / more facial movement never makes the teacher look more certain.
        assert fn(x + abs(dx), lo, hi) <= v


# --- facial dynamics FB -------------------------------------------------------------------------
def test_facial_dynamics_array_frames_hand_value() -> None:
    frames = np.array([[0.0, 1.0], [0.5, 1.0], [0.5, 0.0]])
    # differences: |0.5| + |0| then |0| + |-1|  -> total 1.5 over n = 2 differences
    assert facial_dynamics(frames) == pytest.approx(0.75)
    assert facial_dynamics(frames.tolist()) == pytest.approx(0.75)


def test_facial_dynamics_mapping_frames_drop_blinking_aus() -> None:
    assert {"AU05", "AU07", "AU45"} == EXCLUDED_AUS
    frames = [
        {"AU01_r": 0.0, "AU05_r": 0.0, "AU07_r": 3.0, "AU12_r": 1.0, "AU45_r": 0.0},
        {"AU01_r": 1.0, "AU05_r": 5.0, "AU07_r": 0.0, "AU12_r": 1.5, "AU45_r": 5.0},
        {"AU01_r": 1.0, "AU05_r": 0.0, "AU07_r": 3.0, "AU12_r": 0.5, "AU45_r": 0.0},
    ]
    # Only AU01 and AU12 count: (1 + 0.5) + (0 + 1.0) = 2.5 over 2 differences.
    assert facial_dynamics(frames) == pytest.approx(1.25)
    # Blinking alone is no facial dynamics.
    blinks = [{"AU45_r": 0.0, "AU01_r": 0.2}, {"AU45_r": 5.0, "AU01_r": 0.2}]
    assert facial_dynamics(blinks) == 0.0


@pytest.mark.parametrize("frames", [[], np.zeros((0, 3)), np.ones((1, 4)), [{"AU01_r": 3.0}],
                                    np.ones((5, 0))])
def test_facial_dynamics_fewer_than_two_frames_or_no_aus(frames: object) -> None:
    assert facial_dynamics(frames) == 0.0  # type: ignore[arg-type]


def test_facial_dynamics_bad_shapes_and_missing_aus_are_errors() -> None:
    with pytest.raises(ValueError, match="2-D"):
        facial_dynamics(np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="frame 1 lacks AU12_r"):
        facial_dynamics([{"AU01_r": 0.0, "AU12_r": 1.0}, {"AU01_r": 1.0}])
    # The docstring promises the error for an AU that *some other* frame has, not only frame 0.
    with pytest.raises(ValueError, match="AU12_r"):
        facial_dynamics([{"AU01_r": 0.0}, {"AU01_r": 1.0, "AU12_r": 1.0}])


@PROP
@given(st.lists(st.lists(st.floats(0.0, 5.0), min_size=3, max_size=3), min_size=2, max_size=8))
def test_facial_dynamics_nonnegative_and_scales(rows: list[list[float]]) -> None:
    arr = np.asarray(rows)
    fb = facial_dynamics(arr)
    assert fb >= 0.0
    assert facial_dynamics(2.0 * arr) == pytest.approx(2.0 * fb)
    assert facial_dynamics(arr + 1.0) == pytest.approx(fb)  # only changes matter


# --- Eq. (6) and (7) opinion pools ----------------------------------------------------------------
def test_linear_opinion_pool_hand_values() -> None:
    assert linear_opinion_pool(1.0, 0.0) == 0.5
    assert linear_opinion_pool(0.8, 0.4) == pytest.approx(0.6)


def test_independent_opinion_pool_normalised_hand_values() -> None:
    # rt f / (rt f + (1 - rt)(1 - f))
    assert independent_opinion_pool(0.8, 0.6) == pytest.approx(0.48 / (0.48 + 0.08))
    assert independent_opinion_pool(0.5, 0.9) == pytest.approx(0.9)  # 0.5 is no information
    assert independent_opinion_pool(0.2, 0.2) == pytest.approx(0.04 / (0.04 + 0.64))
    assert independent_opinion_pool(1.0, 1.0) == 1.0
    assert independent_opinion_pool(0.0, 0.3) == 0.0


@pytest.mark.parametrize(("rt", "f"), [(1.0, 0.0), (0.0, 1.0)])
def test_independent_opinion_pool_complete_contradiction_is_half(rt: float, f: float) -> None:
    assert independent_opinion_pool(rt, f) == 0.5


@PROP
@given(unit, unit, unit)
def test_opinion_pools_in_unit_interval_symmetric_monotone(rt: float, f: float, d: float) -> None:
    for pool in (linear_opinion_pool, independent_opinion_pool):
        b = pool(rt, f)
        assert 0.0 <= b <= 1.0
        assert pool(f, rt) == pytest.approx(b)
    assert linear_opinion_pool(min(1.0, rt + d), f) >= linear_opinion_pool(rt, f)
    if 0.0 < f < 1.0:  # away from the contradiction point IOP is increasing in each cue
        assert independent_opinion_pool(min(1.0, rt + d), f) >= (
            independent_opinion_pool(rt, f) - 1e-12)
    # Two agreeing cues make IOP more extreme than either (the point of multiplying opinions).
    if rt > 0.5 and f > 0.5:
        assert independent_opinion_pool(rt, f) >= max(rt, f) - 1e-12


# --- Eq. (8) running mean, Eq. (9) cap ------------------------------------------------------------
def test_behavioural_update_is_running_mean_until_ten() -> None:
    cues = [0.9, 0.1, 0.5, 0.3, 1.0, 0.0, 0.2, 0.8, 0.6, 0.4]
    b = 0.0
    for n, b_i in enumerate(cues, start=1):
        b = behavioural_certainty_update(b, b_i, n)
        assert b == pytest.approx(np.mean(cues[:n]))
    # after the cap alpha_b stays 1/10: exponential average
    b11 = behavioural_certainty_update(b, 1.0, 11)
    assert b11 == pytest.approx(0.9 * b + 0.1)
    assert behavioural_certainty_update(b11, 0.0, 500) == pytest.approx(0.9 * b11)


def test_behavioural_update_first_advice_sets_b_and_n_zero_is_error() -> None:
    assert behavioural_certainty_update(0.0, 0.87, 1) == pytest.approx(0.87)
    assert behavioural_certainty_update(0.3, 0.87, 1) == pytest.approx(0.87)
    with pytest.raises(ValueError, match="n_phi"):
        behavioural_certainty_update(0.5, 0.5, 0)


@PROP
@given(unit, unit, st.integers(1, 50))
def test_behavioural_update_between_old_and_new(b: float, b_i: float, n: int) -> None:
    new = behavioural_certainty_update(b, b_i, n)
    assert min(b, b_i) - 1e-12 <= new <= max(b, b_i) + 1e-12


@pytest.mark.parametrize(("b_i", "expected"), [(1.0, 0.1), (0.95, 0.1), (0.1, 0.1), (0.05, 0.05),
                                               (0.0, 0.0)])
def test_advice_module_increment_cap(b_i: float, expected: float) -> None:
    assert advice_module_increment(b_i) == pytest.approx(expected)


def test_advice_module_increment_custom_cap() -> None:
    assert advice_module_increment(0.7, cap=0.5) == 0.5
    assert advice_module_increment(0.3, cap=0.5) == 0.3


# --- Eq. (10)-(14) -------------------------------------------------------------------------------
def test_trust_is_the_minimum() -> None:
    assert trust(0.4, 0.9, 0.7) == 0.4
    assert trust(1.0, 0.2, 0.7) == 0.2
    assert trust(1.0, 1.0, 0.05) == 0.05
    assert trust(1.0, 1.0, 1.0) == 1.0  # every indicator switched off: full trust


@pytest.mark.parametrize(
    ("episode", "expected"),
    [(0, 0.0), (10, 0.0), (20, 0.0), (21, 0.05), (30, 0.5), (39, 0.95), (40, 1.0), (100, 1.0)],
)
def test_self_confidence_schedule(episode: int, expected: float) -> None:
    assert self_confidence(episode, 20, 0.05) == pytest.approx(expected)


def test_self_confidence_other_parameters() -> None:
    assert self_confidence(5, 0, 0.1) == pytest.approx(0.5)
    assert self_confidence(7, 2.5, 0.2) == pytest.approx(0.9)
    assert self_confidence(100, 0, 0.0) == 0.0  # zero slope: never self-confident


@PROP
@given(st.integers(0, 500), st.floats(0, 200), st.floats(0, 1))
def test_self_confidence_in_unit_interval_and_nondecreasing(e: int, e_start: float,
                                                            slope: float) -> None:
    t = self_confidence(e, e_start, slope)
    assert 0.0 <= t <= 1.0
    assert self_confidence(e + 1, e_start, slope) >= t


@pytest.mark.parametrize("fn", [shared_control_beta, rejection_probability])
@pytest.mark.parametrize(
    ("t_h", "t_q", "expected"),
    [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.7, 0.1, 0.3), (0.7, 0.6, 0.6), (1.0, 1.0, 1.0),
     (0.9, 0.05, 0.1)],
)
def test_beta_and_p_reject_hand_values(fn, t_h: float, t_q: float,  # type: ignore[no-untyped-def]
                                       expected: float) -> None:
    assert fn(t_h, t_q) == pytest.approx(expected)


@PROP
@given(unit, unit, unit)
def test_beta_and_p_reject_ranges_and_monotonicity(t_h: float, t_q: float, d: float) -> None:
    for fn in (shared_control_beta, rejection_probability):
        p = fn(t_h, t_q)
        assert 0.0 <= p <= 1.0
        assert p >= t_q  # self-confidence alone is a floor (Eq. 12 "the policy still takes over")
        assert fn(min(1.0, t_h + d), t_q) <= p  # more trust in the advice, less policy
        assert fn(t_h, min(1.0, t_q + d)) >= p


@pytest.mark.parametrize(("v", "expected"), [(0, 1.0), (1, 1.0), (4, 0.5), (100, 0.1)])
def test_exploration_epsilon(v: int, expected: float) -> None:
    assert exploration_epsilon(v) == pytest.approx(expected)
    assert isinstance(exploration_epsilon(v), float)


@PROP
@given(st.integers(1, 10_000))
def test_exploration_epsilon_decreasing(v: int) -> None:
    eps = exploration_epsilon(v)
    assert 0.0 < eps <= 1.0
    assert exploration_epsilon(v + 1) < eps
    assert eps == pytest.approx(1.0 / math.sqrt(v))
