"""Pure indicator functions of LUNAA, one per equation of the paper (Sec. III-A to III-E).

Every function is free of I/O and of state; the learner keeps the tables and calls these.
Other labs' scripts import them by these names, so the names and signatures are a contract.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike

#: AUs excluded from facial dynamics after the paper's pilot analysis (blinking related).
EXCLUDED_AUS: frozenset[str] = frozenset({"AU05", "AU07", "AU45"})

K = TypeVar("K", bound=Hashable)


def _clip01(x: float) -> float:
    return min(1.0, max(0.0, x))


def consistency(history: Sequence[Hashable], advised: Hashable) -> float:
    """Consistency c(s, a_h), Eq. (2): ``max(0, (N_ah / N_Phi - 0.5) / 0.5)``.

    ``history`` is the state's advice history Phi(s) (the last N_Phi advised actions, the caller
    keeps at most 10), ``advised`` the action a_h whose consistency is asked for.

    Edge cases:
    - empty history: 0.0 (no advice seen, so nothing to trust; the learner never asks for the
      trust of an action it has not been advised, because H(s, .) is then all zero, Eq. 13);
    - ``N_Phi`` is ``len(history)``, i.e. the advice seen so far while fewer than 10 are stored,
      so a single advice gives c = 1 and two different advices give c = 0 for both.
    """
    n_phi = len(history)
    if n_phi == 0:
        return 0.0
    n_ah = sum(1 for a in history if a == advised)
    return max(0.0, (n_ah / n_phi - 0.5) / 0.5)


def retro_optimality(r_max: Mapping[K, float], key: K) -> float:
    """Retro-optimality o(s, a_h), Eq. (3): ``(R_max[key] - min R_max) / (max R_max - min R_max)``.

    ``r_max`` maps every (state, advised action) pair seen so far to the highest cumulative episode
    reward R_xi observed in an episode in which that advice was given; ``key`` is (s, a_h).

    Edge cases:
    - ``key`` not in ``r_max`` (the advice has not finished an episode yet): 1.0, there is no
      evidence against it yet, and the paper says the indicator helps "as soon as the agent has
      experienced ways to achieve a higher reward";
    - a single entry, or max == min (every advice led to the same return): 1.0, for the same
      reason: no advice is retrospectively worse than another.
    """
    if key not in r_max:
        return 1.0
    values = r_max.values()
    lo, hi = min(values), max(values)
    if hi == lo:
        return 1.0
    return (r_max[key] - lo) / (hi - lo)


def _threshold_certainty(x: float, x_min: float, x_max: float, name: str) -> float:
    if x_max < x_min:
        raise ValueError(f"{name}_max ({x_max}) must not be below {name}_min ({x_min})")
    if x_max == x_min:
        # A step at the single threshold: at or below it is certain, above it uncertain.
        return 1.0 if x <= x_min else 0.0
    return 1.0 - _clip01((x - x_min) / (x_max - x_min))


def response_time_certainty(rt: float, rt_min: float, rt_max: float) -> float:
    """Response-time certainty rt(s, a_h), Eq. (4): ``1 - clip((RT - RT_min)/(RT_max - RT_min))``.

    ``rt``, ``rt_min`` and ``rt_max`` share one unit (the services use milliseconds). 1 is certain,
    0 uncertain.

    Edge cases: RT_max == RT_min is a step (1.0 when RT <= RT_min, else 0.0); RT_max < RT_min is
    a configuration error and raises ``ValueError``.
    """
    return _threshold_certainty(rt, rt_min, rt_max, "rt")


def facial_dynamics(au_frames: Sequence[Mapping[str, float]] | ArrayLike) -> float:
    """Facial dynamics FB (Sec. III-C.2): mean over frames of the summed absolute AU differences.

    ``FB = 1/n * sum_AUs sum_{i=t-n}^{t} |AU_i - AU_{i+1}|`` over the frames between showing the
    advice options and the advice. ``au_frames`` is either a sequence of ``{"AU01_r": 0.3, ...}``
    mappings (OpenFace names; AU05, AU07 and AU45 are dropped here) or a 2-D array of shape
    (frames, AUs) whose columns the caller has already selected.

    Edge cases: fewer than two frames give 0.0 (no movement can be seen); n is the number of
    differences (frames - 1), so FB is the mean per-frame change summed over AUs. Mappings that
    lack an AU some other frame has are an error (``ValueError``), because a silent zero would
    read as movement.
    """
    if isinstance(au_frames, Sequence) and au_frames and isinstance(au_frames[0], Mapping):
        frames: Sequence[Mapping[str, float]] = au_frames  # type: ignore[assignment]
        names = sorted({k for f in frames for k in f if _au_code(k) not in EXCLUDED_AUS})
        rows = []
        for i, frame in enumerate(frames):
            missing = [n for n in names if n not in frame]
            if missing:
                raise ValueError(f"AU frame {i} lacks {', '.join(missing)}")
            rows.append([float(frame[n]) for n in names])
        arr = np.asarray(rows, dtype=float)
    else:
        arr = np.asarray(au_frames, dtype=float)
    if arr.ndim != 2:
        if arr.size == 0:
            return 0.0
        raise ValueError(f"AU frames must be 2-D (frames, AUs), got shape {arr.shape}")
    if arr.shape[0] < 2 or arr.shape[1] == 0:
        return 0.0
    return float(np.abs(np.diff(arr, axis=0)).sum() / (arr.shape[0] - 1))


def _au_code(name: str) -> str:
    """``'AU05_r'`` -> ``'AU05'``; names without a suffix are returned as they are."""
    return name.split("_", 1)[0]


def facial_certainty(fb: float, fb_min: float, fb_max: float) -> float:
    """Facial certainty f(s, a_h), Eq. (5): ``1 - clip((FB - FB_min)/(FB_max - FB_min))``.

    Edge cases as :func:`response_time_certainty`: FB_max == FB_min is a step, FB_max < FB_min
    raises ``ValueError``.
    """
    return _threshold_certainty(fb, fb_min, fb_max, "fb")


def linear_opinion_pool(rt: float, f: float) -> float:
    """Behavioural certainty by Linear Opinion Pool with equal weights, Eq. (6): 0.5 (rt + f)."""
    return 0.5 * (rt + f)


def independent_opinion_pool(rt: float, f: float) -> float:
    """Behavioural certainty by Independent Opinion Pool, Eq. (7): b proportional to rt * f.

    The paper gives only the proportionality. We normalise over the two outcomes {certain,
    uncertain}: ``rt f / (rt f + (1 - rt)(1 - f))``, the usual IOP of two binary opinions.
    Edge case: when the opinions contradict each other completely (rt = 1, f = 0 or the reverse)
    the normaliser is 0 and we return 0.5 (no information).
    """
    certain = rt * f
    uncertain = (1.0 - rt) * (1.0 - f)
    total = certain + uncertain
    if total == 0.0:
        return 0.5
    return certain / total


ALPHA_B_CAP = 10
"""Cap of N_Phi in alpha_b = 1 / N_Phi of Eq. (8): the paper's history length. A fixed
constant, not ``LunaaConfig.n_phi``: a configured history length leaves Eq. (8) as it is."""


def behavioural_certainty_update(b: float, b_i: float, n_phi: int) -> float:
    """Weighted behavioural indicator b(s, a_h), Eq. (8): ``(1 - alpha_b) b + alpha_b b_i``.

    ``alpha_b = 1 / N_Phi`` where ``N_Phi`` is the number of advices of a_h seen in s so far,
    capped at :data:`ALPHA_B_CAP` (10, the paper's history length), so the first advice sets
    b = b_i and b is the running mean of the cues until the cap, an exponential average after
    it. ``n_phi`` must be >= 1.
    """
    if n_phi < 1:
        raise ValueError("n_phi must be at least 1 (the advice being added counts)")
    alpha_b = 1.0 / min(n_phi, ALPHA_B_CAP)
    return (1.0 - alpha_b) * b + alpha_b * b_i


def advice_module_increment(b_i: float, cap: float = 0.1) -> float:
    """Increment of the human-advice module, Eq. (9): ``H(s, a_h) += min(0.1, b_i)``."""
    return min(cap, b_i)


def trust(c: float, o: float, b: float) -> float:
    """Trust in human advice t_h(s, a_h), Eq. (10): ``min(c, o, b)``.

    Pass 1.0 for an indicator that is switched off (e.g. LUNAA-CR passes b = 1); with every
    indicator off this is the full trust of T-SC and the advice module.
    """
    return min(c, o, b)


def self_confidence(episode: int, e_start: float, slope: float) -> float:
    """Self-confidence t_q in episode e, Eq. (11): ``min(1, max(0, e - e_start) * slope)``.

    ``episode`` counts from 0 (the first episode), as Algorithm 1's counter e.
    """
    return min(1.0, max(0.0, episode - e_start) * slope)


def shared_control_beta(t_h: float, t_q: float) -> float:
    """Shared-control parameter beta(s), Eq. (12): ``max(1 - t_h(s, a_h_max), t_q)``.

    beta is the probability of acting on the agent's own epsilon-greedy Q policy; the advice
    module's action is taken with probability 1 - beta (Algorithm 1, lines 15-19). Eq. (13) in
    the paper's text writes P(argmax H) = beta, which contradicts Eq. (12)'s own reading ("the
    policy still takes over") and Algorithm 1; we follow Algorithm 1.
    """
    return max(1.0 - t_h, t_q)


def rejection_probability(t_h: float, t_q: float) -> float:
    """Probability of rejecting given advice, Eq. (14): ``max(1 - t_h(s, a_h), t_q)``."""
    return max(1.0 - t_h, t_q)


def exploration_epsilon(visits: int) -> float:
    """Exploration rate of the epsilon-greedy policy, Eq. (13): ``1 / sqrt(v(s))``.

    Edge case: v(s) = 0 (never visited, only possible outside Algorithm 1, which counts the visit
    before acting) gives 1.0.
    """
    return 1.0 if visits <= 0 else 1.0 / float(np.sqrt(visits))
