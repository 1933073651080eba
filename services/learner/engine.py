"""Vectorised LUNAA engine: every experiment of a comparison at once as numpy arrays, Q[exp, s, a].

The fast path behind the gridworld figures. It replays the reference loop (reference.py) on the
same random draws and gives the same curves: experiment k draws from the k-th child of
``SeedSequence(seed)``; every training episode takes one block ``rng.random((M, N_UNIFORMS))``,
the evaluation after it ``rng.random((eval_runs, M, N_UNIFORMS))`` (see agent.py for the
columns). Training steps run all experiments in lockstep (one step of every unfinished episode
per array operation); evaluation runs all ``experiments x eval_runs`` agents in lockstep, each
reading its experiment's frozen tables through per-state policy tables built once per episode.
The tables live in :class:`~services.learner.learners.Learners`, the advice comes from an
:class:`~services.learner.advice_source.AdviceSource`.

:func:`run_replay` is the same loop for recorded sessions (services/replay): one MDP table per
episode (the sorting task's transitions depend on the episode's object), evaluation run j on
``eval_tables[j % len(eval_tables)]``, advice from :class:`RecordedAdvice` instead of the
simulated teacher (a state without recorded advice gets none: shared control), and one explicit
``SeedSequence`` per experiment.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.learner.advice_source import (
    AdviceSource,
    RecordedAdvice,
    ReplayedAdvice,
    SimulatedAdvice,
    advise_many,
)
from services.learner.agent import N_UNIFORMS, U_ACTION, U_EPS, U_REJECT, U_SHARE, U_START
from services.learner.config import LunaaConfig
from services.learner.indicators import self_confidence
from services.learner.learners import EngineTables, Learners
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import REWARD_TRUNCATED, GridWorldEnv, Tables
from services.robot_sim.teacher import SimulatedTeacher

__all__ = ["EngineResult", "EngineTables", "RecordedAdvice", "advise_many", "run_engine",
           "run_experiments", "run_replay"]

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]


@dataclass(frozen=True)
class EngineResult:
    """Curves (experiments, episodes), the final tables, and the agent-steps actually taken."""

    curves: Floats
    tables: EngineTables
    training_steps: int
    eval_steps: int


def _train_episode(lrn: Learners, tables: Tables, source: AdviceSource, block: Floats,
                   advising: bool, t_q: float, module: tuple[Ints, Floats] | None,
                   episode: int = 0) -> tuple[Floats, int]:
    """One training episode of every experiment in lockstep (lines 5-25); returns R_xi, steps.

    ``module`` is ``advice_module`` of every row with this episode's t_q: without advice, H and
    the indicators do not change during the episode, so it is tabulated once.
    """
    if advising:
        source.begin_episode(episode)
    n, m = block.shape[0], block.shape[1]
    n_a, n_s = lrn.n_a, lrn.n_s
    starts = tables.start_states
    s: Ints = starts[(block[:, 0, U_START] * len(starts)).astype(np.int64)]  # line 5
    base: Ints = np.arange(n, dtype=np.int64) * n_s
    r_xi: Floats = np.zeros(n)
    e: Ints = np.arange(n, dtype=np.int64)  # experiments whose episode is still running
    steps = 0
    cfg = lrn.config
    for i in range(m):  # line 6
        u = block[e, i]
        rows = base[e] + s
        steps += len(e)
        lrn.v[rows] += 1  # line 7
        if advising:
            a = _advising_step(lrn, source, episode, e, rows, s, u, t_q)
        else:  # lines 13-20
            a = lrn.epsilon_greedy(rows, s, u)
            if module is not None:
                a_mod, threshold = module
                a = np.where(u[:, U_SHARE] < threshold[rows], a_mod[rows], a)
        sa = s * n_a + a  # line 22
        s2 = tables.next_state.ravel()[sa]
        r = tables.reward.ravel()[sa]
        terminal = tables.terminal.ravel()[sa]
        if i == m - 1:
            r = np.where(terminal, r, REWARD_TRUNCATED)
        # line 23, Eq. (1): same expression order as LunaaAgent.update_q.
        q_next = lrn.Q[base[e] + s2].max(axis=1)
        target = np.where(terminal, r, r + cfg.gamma * q_next)
        q = lrn.Q[rows, a]
        lrn.Q[rows, a] = q + cfg.alpha * (target - q)
        r_xi[e] += r  # line 24
        keep = ~terminal
        if not keep.all():
            e, s = e[keep], s2[keep]
            if len(e) == 0:
                break
        else:
            s = s2
    return r_xi, steps


def _advising_step(lrn: Learners, source: AdviceSource, episode: int, e: Ints, rows: Ints,
                   s: Ints, u: Floats, t_q: float) -> Ints:
    """One step of an advising episode: lines 8-12 where there is advice, else 13-20."""
    a_h, b_i, has = source.advise(episode, e, s, u)
    if has.all():
        return _take_advice(lrn, rows, s, a_h, b_i, u, t_q)
    a: Ints = np.empty(len(e), dtype=np.int64)
    if has.any():
        a[has] = _take_advice(lrn, rows[has], s[has], a_h[has], b_i[has], u[has], t_q)
    no = ~has
    if no.any():  # the shared-control policy of the tables as they are at this step
        r, un = rows[no], u[no]
        act = lrn.epsilon_greedy(r, s[no], un)
        a_mod, threshold = lrn.advice_module(r, t_q)
        a[no] = np.where(un[:, U_SHARE] < threshold, a_mod, act)
    return a


def _take_advice(lrn: Learners, rows: Ints, s: Ints, a_h: Ints, b_i: Floats, u: Floats,
                 t_q: float) -> Ints:
    """Algorithm 1 lines 9-11: learn from the advice, then follow it or reject it, Eq. (14)."""
    lrn.receive_advice(rows, s, a_h, b_i)
    if not lrn.config.reject_advice:
        return a_h
    p_reject = np.maximum(1.0 - lrn.trust(rows, a_h), t_q)  # Eq. (14)
    rejected = u[:, U_REJECT] < p_reject
    if not rejected.any():
        return a_h
    # Rejected: the agent "instead follows its learned policy", the epsilon-greedy Q.
    out: Ints = np.where(rejected, lrn.epsilon_greedy(rows, s, u), a_h)
    return out


def _evaluate(lrn: Learners, tables: Tables, block: Floats, explore: bool,
              module: tuple[Ints, Floats] | None, integral: bool,
              stacked: tuple[Ints, Floats, Bools, Ints] | None = None) -> tuple[Floats, int]:
    """Mean return of every experiment's evaluation runs, all runs in lockstep; and steps.

    ``block`` is (n, eval_runs, M, N_UNIFORMS). Tables are frozen, so the shared-control policy
    (Eq. 13) is tabulated per (experiment, state) (``module`` from advice_module with the
    next episode's t_q, greedy Q, epsilon) and the runs only look it up. ``integral`` says
    that every return is a sum of small integers, so any order of summation gives the same mean.
    ``stacked`` is (next_state, reward, terminal) of several tables flattened ``[t, s, a]`` and
    the offset ``t * S * A`` of every evaluation run's table (run_replay); None uses ``tables``.
    """
    n, runs, m = block.shape[0], block.shape[1], block.shape[2]
    n_s, n_a = lrn.n_s, lrn.n_a
    every = np.arange(n * n_s, dtype=np.int64)
    greedy = np.argmax(lrn.Q, axis=1)
    eps = lrn.epsilon(every) if explore else None
    g = n * runs
    u = block.reshape(g, m, N_UNIFORMS)
    base = np.repeat(np.arange(n, dtype=np.int64) * n_s, runs)
    starts = tables.start_states
    s: Ints = starts[(u[:, 0, U_START] * len(starts)).astype(np.int64)]
    if stacked is None:
        next_state, reward = tables.next_state.ravel(), tables.reward.ravel()
        terminal = tables.terminal.ravel()
        offset = None
    else:
        next_state, reward, terminal, run_offset = stacked
        offset = np.tile(run_offset, n)
    returns = np.zeros(g)
    rewards = None if integral else np.zeros((g, m))
    agents: Ints = np.arange(g, dtype=np.int64)  # runs still going
    steps = 0
    for i in range(m):
        rows = base[agents] + s
        a = greedy[rows]
        if eps is not None:
            a = np.where(u[agents, i, U_EPS] < eps[rows],
                         lrn.random_action(s, u[agents, i, U_ACTION]), a)
        if module is not None:
            a = np.where(u[agents, i, U_SHARE] < module[1][rows], module[0][rows], a)
        sa = s * n_a + a if offset is None else offset[agents] + s * n_a + a
        r = reward[sa]
        term = terminal[sa]
        if i == m - 1:
            r = np.where(term, r, REWARD_TRUNCATED)
        returns[agents] += r
        if rewards is not None:
            rewards[agents, i] = r
        steps += len(agents)
        if i == m - 1:
            break
        keep = ~term
        agents, s = agents[keep], next_state[sa[keep]]
        if len(agents) == 0:
            break
    if rewards is None:  # integer rewards: every order of summation is exact
        total = returns.reshape(n, runs).sum(axis=1)
    else:  # the reference's order: run by run, step by step
        total = np.cumsum(rewards.reshape(n, runs * m), axis=1)[:, -1]
    return total / runs, steps


def run_engine(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
               spec: RunSpec, seed: int, n_experiments: int,
               on_episode: Callable[[int], None] | None = None) -> EngineResult:
    """Algorithm 1 for ``n_experiments`` experiments at once; curves, final tables and steps.

    ``on_episode(e)`` is called after episode e has been trained and evaluated (for progress).
    """
    if n_experiments < 1:
        raise ValueError(f"n_experiments must be at least 1, got {n_experiments}")
    seeds = np.random.SeedSequence(seed).spawn(n_experiments)
    return _run(config, [env.tables], None, SimulatedAdvice(teacher), spec, seeds,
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
    source = ReplayedAdvice(advice, len(seeds), first.valid.shape[0])
    return _run(config, episode_tables, eval_tables, source, spec, seeds, m, on_episode)


def _run(config: LunaaConfig, episode_tables: Sequence[Tables],
         eval_tables: Sequence[Tables] | None, source: AdviceSource,
         spec: RunSpec, seeds: Sequence[np.random.SeedSequence], m: int,
         on_episode: Callable[[int], None] | None) -> EngineResult:
    if spec.eval_runs < 1:
        raise ValueError(f"eval_runs must be at least 1, got {spec.eval_runs}")
    if spec.episodes < 0:
        raise ValueError(f"episodes must not be negative, got {spec.episodes}")
    tables = episode_tables[0]
    runs, n = spec.eval_runs, len(seeds)
    rngs = [np.random.default_rng(c) for c in seeds]
    lrn = Learners(config, tables, n)
    curves: Floats = np.empty((n, spec.episodes))
    train_block: Floats = np.empty((n, m, N_UNIFORMS))
    eval_block: Floats = np.empty((n, runs, m, N_UNIFORMS))
    every = np.arange(n * lrn.n_s, dtype=np.int64)
    every_table = [*episode_tables, *(eval_tables or ())]
    r_all = np.append(np.concatenate([t.reward.ravel() for t in every_table]), REWARD_TRUNCATED)
    integral = bool(np.all(r_all == np.round(r_all))
                    and np.abs(r_all).max() * m * runs < 2.0**52)
    stacked = None
    if eval_tables is not None:
        size = lrn.n_s * lrn.n_a
        stacked = (np.concatenate([t.next_state.ravel() for t in eval_tables]),
                   np.concatenate([t.reward.ravel() for t in eval_tables]),
                   np.concatenate([t.terminal.ravel() for t in eval_tables]),
                   (np.arange(runs, dtype=np.int64) % len(eval_tables)) * size)
    module = lrn.advice_module(every, _t_q(config, 0)) if config.uses_advice else None
    training_steps = eval_steps = 0
    for episode in range(spec.episodes):  # line 4
        for k, rng in enumerate(rngs):
            rng.random(out=train_block[k])
        advising = config.uses_advice and episode < spec.advice_episodes
        r_xi, steps = _train_episode(lrn, episode_tables[episode % len(episode_tables)],
                                     source, train_block, advising, _t_q(config, episode),
                                     module, episode)
        training_steps += steps
        lrn.end_episode(r_xi)  # lines 26-30
        if config.uses_advice:  # the tables the evaluation and the next episode act on
            module = lrn.advice_module(every, _t_q(config, episode + 1))
        for k, rng in enumerate(rngs):
            rng.random(out=eval_block[k])
        curves[:, episode], steps = _evaluate(lrn, tables, eval_block, spec.eval_explore, module,
                                              integral, stacked)
        eval_steps += steps
        if on_episode is not None:
            on_episode(episode)
    return EngineResult(curves, lrn.result_tables(n), training_steps, eval_steps)


def _t_q(config: LunaaConfig, episode: int) -> float:
    """Self-confidence t_q, Eq. (11); 0 without self-confidence (the advice module)."""
    if not config.self_confidence:
        return 0.0
    return self_confidence(episode, config.e_start, config.slope)


def run_experiments(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
                    spec: RunSpec, seed: int, n_experiments: int) -> np.ndarray:
    """Curves of shape (experiments, episodes), equal to reference.run_experiments."""
    return run_engine(config, env, teacher, spec, seed, n_experiments).curves
