"""The LUNAA engine: every experiment of a comparison in compiled loops (numba), Q[exp, s, a].

The fast path behind the gridworld figures and services/replay. It replays the reference loop
(reference.py) on the same random draws and gives the same curves, bitwise: experiment k draws
from the k-th child of ``SeedSequence(seed)``; every training episode takes one block
``rng.random((M, N_UNIFORMS))``, the evaluation after it ``rng.random((eval_runs, M,
N_UNIFORMS))`` (see agent.py for the columns). The kernels (kernels.py) read those uniforms
straight from each experiment's PCG64 stream (pcg64.py) and jump over the ones no decision
needs. This module checks the inputs, lays the tables out as arrays, runs one kernel call per
episode (all experiments) and gives the results back. The advice comes from an
:class:`~services.learner.advice_source.AdviceSource`.

:func:`run_replay` is the same loop for recorded sessions (services/replay): one MDP table per
episode (the sorting task's transitions depend on the episode's object), evaluation run j on
``eval_tables[j % len(eval_tables)]``, advice from :class:`RecordedAdvice` instead of the
simulated teacher (a state without recorded advice gets none: shared control), and one explicit
``SeedSequence`` per experiment.

The kernels are compiled on first use and cached on disk (numba ``cache=True``, in
``__pycache__``), so only the first run after an install or a change of the kernels pays the
compilation (docs/PERFORMANCE.md gives the figures).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.learner import kernels
from services.learner.advice_source import (
    AdviceSource,
    RecordedAdvice,
    ReplayedAdvice,
    SimulatedAdvice,
)
from services.learner.agent import N_UNIFORMS
from services.learner.config import LunaaConfig
from services.learner.indicators import ALPHA_B_CAP, self_confidence
from services.learner.pcg64 import jump_table, stream_states
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import GridWorldEnv, Tables
from services.robot_sim.teacher import SimulatedTeacher

__all__ = ["EngineResult", "EngineTables", "RecordedAdvice", "run_engine", "run_experiments",
           "run_replay"]

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]

EngineTables = kernels.Tables
"""The tables of Algorithm 1 of every experiment at the end of training, ``[exp, s, a]``."""


@dataclass(frozen=True)
class EngineResult:
    """Curves (experiments, episodes), the final tables, and the agent-steps actually taken."""

    curves: Floats
    tables: EngineTables
    training_steps: int
    eval_steps: int


def run_engine(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
               spec: RunSpec, seed: int, n_experiments: int,
               on_episode: Callable[[int], None] | None = None) -> EngineResult:
    """Algorithm 1 for ``n_experiments`` experiments at once; curves, final tables and steps.

    ``on_episode(e)`` is called after episode e has been trained and evaluated (for progress).
    """
    if n_experiments < 1:
        raise ValueError(f"n_experiments must be at least 1, got {n_experiments}")
    seeds = np.random.SeedSequence(seed).spawn(n_experiments)
    return _run(config, [env.tables], [env.tables], SimulatedAdvice(teacher), spec, seeds,
                env.max_steps, on_episode)


def run_replay(config: LunaaConfig, episode_tables: Sequence[Tables],
               eval_tables: Sequence[Tables], advice: RecordedAdvice, spec: RunSpec,
               seeds: Sequence[np.random.SeedSequence],
               on_episode: Callable[[int], None] | None = None) -> EngineResult:
    """Algorithm 1 on recorded advice, one experiment per seed (services/replay's fast path).

    Training episode e runs on ``episode_tables[e % len(episode_tables)]`` and gets recorded
    advice (see :class:`RecordedAdvice`) while ``e < spec.advice_episodes``; evaluation run j
    after every episode runs on ``eval_tables[j % len(eval_tables)]``. Experiment k draws from
    ``seeds[k]`` the blocks the module docstring describes. All tables share ``valid``.
    """
    if not seeds:
        raise ValueError("run_replay needs at least one seed")
    if not episode_tables or not eval_tables:
        raise ValueError("run_replay needs episode and evaluation tables")
    first = episode_tables[0]
    for t in (*episode_tables, *eval_tables):
        if t.next_state.shape != first.next_state.shape or not np.array_equal(t.valid,
                                                                               first.valid):
            raise ValueError("run_replay: every table needs the same states, actions and valid")
    m = max(t.max_steps for t in (*episode_tables, *eval_tables))
    return _run(config, episode_tables, eval_tables, ReplayedAdvice(advice), spec, seeds, m,
                on_episode)


def _run(config: LunaaConfig, episode_tables: Sequence[Tables], eval_tables: Sequence[Tables],
         source: AdviceSource, spec: RunSpec, seeds: Sequence[np.random.SeedSequence], m: int,
         on_episode: Callable[[int], None] | None) -> EngineResult:
    if spec.eval_runs < 1:
        raise ValueError(f"eval_runs must be at least 1, got {spec.eval_runs}")
    if spec.episodes < 0:
        raise ValueError(f"episodes must not be negative, got {spec.episodes}")
    n = len(seeds)
    mdp = _mdp(episode_tables, eval_tables)
    n_s, n_a = mdp.valid.shape
    t = _tables(mdp.valid, n, config.n_phi)
    p = kernels.Params(
        gamma=float(config.gamma), alpha=float(config.alpha), n_phi=int(config.n_phi),
        h_increment_cap=float(config.h_increment_cap), alpha_b_cap=ALPHA_B_CAP,
        uses_advice=config.uses_advice, uses_b=config.uses_b,
        use_c="c" in config.indicators, use_r="r" in config.indicators,
        use_b="b" in config.indicators, reject_advice=config.reject_advice,
        eval_explore=spec.eval_explore, m=m, eval_runs=spec.eval_runs)
    adv = source.arrays(n, n_s)
    streams = stream_states(list(seeds))
    jumps = jump_table((m + 2) * N_UNIFORMS)  # longer than any jump the kernels make
    curves: Floats = np.empty((n, spec.episodes))
    err = np.zeros(2, dtype=np.int64)
    training_steps = eval_steps = 0
    for episode in range(spec.episodes):  # line 4
        advising = config.uses_advice and episode < spec.advice_episodes
        train, evaluation = kernels.run_episode(
            t, p, mdp, adv, streams, jumps, episode, advising,
            _t_q(config, episode), _t_q(config, episode + 1), curves, err)
        if train == kernels.ERR_INVALID_ADVICE:
            raise ValueError(f"advised action {err[1]} is not possible in state {err[0]}")
        training_steps += train
        eval_steps += evaluation
        if on_episode is not None:
            on_episode(episode)
    return EngineResult(curves, t, training_steps, eval_steps)


def _mdp(episode_tables: Sequence[Tables], eval_tables: Sequence[Tables]) -> kernels.MDP:
    """The kernels' view of the MDP tables: stacks, padded start states, possible actions."""
    valid = np.ascontiguousarray(episode_tables[0].valid, dtype=bool)
    n_valid = valid.sum(axis=1).astype(np.int64)
    # valid_list[s, j]: the j-th possible action of s (padding repeats the last one).
    order = np.argsort(~valid, axis=1, kind="stable").astype(np.int64)
    valid_list = np.take_along_axis(order, np.minimum(
        np.arange(valid.shape[1])[None, :], np.maximum(n_valid - 1, 0)[:, None]), axis=1)
    n_starts = np.array([len(t.start_states) for t in episode_tables], dtype=np.int64)
    starts = np.zeros((len(episode_tables), max(int(n_starts.max()), 1)), dtype=np.int64)
    for k, t in enumerate(episode_tables):
        starts[k, :n_starts[k]] = t.start_states

    def stack(tables: Sequence[Tables], name: str, dtype: type) -> NDArray[Any]:
        return np.ascontiguousarray(np.stack([getattr(t, name) for t in tables]), dtype=dtype)

    return kernels.MDP(
        stack(episode_tables, "next_state", np.int64), stack(episode_tables, "reward",
                                                             np.float64),
        stack(episode_tables, "terminal", np.bool_), stack(eval_tables, "next_state", np.int64),
        stack(eval_tables, "reward", np.float64), stack(eval_tables, "terminal", np.bool_),
        starts, n_starts, valid, np.ascontiguousarray(valid_list), n_valid)


def _tables(valid: Bools, n: int, n_phi: int) -> kernels.Tables:
    """Algorithm 1 lines 1-2 for n experiments: Q = 0 where possible, else -inf; all else 0
    (o = 1: no advice is retrospectively worse than another yet)."""
    n_s, n_a = valid.shape
    return kernels.Tables(
        Q=np.tile(np.where(valid, 0.0, -np.inf), (n, 1, 1)), H=np.zeros((n, n_s, n_a)),
        v=np.zeros((n, n_s), dtype=np.int64), b=np.zeros((n, n_s, n_a)),
        n_advised=np.zeros((n, n_s, n_a), dtype=np.int64), o=np.ones((n, n_s, n_a)),
        history=np.zeros((n, n_s, max(n_phi, 1)), dtype=np.int64),
        history_len=np.zeros((n, n_s), dtype=np.int64),
        history_pos=np.zeros((n, n_s), dtype=np.int64),
        history_count=np.zeros((n, n_s, n_a), dtype=np.int64), r_max=np.zeros((n, n_s, n_a)),
        r_max_seen=np.zeros((n, n_s, n_a), dtype=bool), xi=np.zeros((n, n_s, n_a), dtype=bool))


def _t_q(config: LunaaConfig, episode: int) -> float:
    """Self-confidence t_q, Eq. (11); 0 without self-confidence (the advice module)."""
    if not config.self_confidence:
        return 0.0
    return self_confidence(episode, config.e_start, config.slope)


def run_experiments(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
                    spec: RunSpec, seed: int, n_experiments: int) -> np.ndarray:
    """Curves of shape (experiments, episodes), equal to reference.run_experiments."""
    return run_engine(config, env, teacher, spec, seed, n_experiments).curves
