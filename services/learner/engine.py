"""Vectorised LUNAA engine: every experiment of a comparison at once as numpy arrays, Q[exp, s, a].

The fast path behind the gridworld figures. It replays the reference loop (reference.py) on the
same random draws and gives the same curves: experiment k draws from the k-th child of
``SeedSequence(seed)``; every training episode takes one block ``rng.random((M, N_UNIFORMS))``,
the evaluation after it ``rng.random((eval_runs, M, N_UNIFORMS))`` (see agent.py for the
columns). Training steps run all experiments in lockstep (one step of every unfinished episode
per array operation); evaluation runs all ``experiments x eval_runs`` agents in lockstep, each
reading its experiment's frozen tables through per-state policy tables built once per episode.

Internally every per-experiment table is stored flat, one row per (experiment, state):
``Q[exp * S + s, a]``; :class:`EngineTables` gives them back as ``[exp, s, a]``.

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

from services.learner.agent import (
    N_UNIFORMS,
    U_ACTION,
    U_B,
    U_EPS,
    U_FLIP,
    U_REJECT,
    U_SHARE,
    U_START,
    U_TEACHER,
)
from services.learner.config import LunaaConfig
from services.learner.indicators import self_confidence
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import REWARD_TRUNCATED, GridWorldEnv, Tables
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]

#: Cap of N_Phi in alpha_b = 1 / N_Phi of Eq. (8), as indicators.behavioural_certainty_update.
_ALPHA_B_CAP = 10


@dataclass(frozen=True)
class EngineTables:
    """The tables of Algorithm 1 of every experiment at the end of training, ``[exp, s, a]``.

    ``history`` is Phi(s) as a ring buffer ``[exp, s, N_Phi]``: its ``history_len[exp, s]``
    stored entries start at ``history_pos`` minus ``history_len`` (mod N_Phi), oldest first;
    ``history_count[exp, s, a]`` counts a in it. ``r_max`` is valid where ``r_max_seen``.
    """

    Q: Floats
    H: Floats
    v: Ints
    b: Floats
    n_advised: Ints
    o: Floats
    history: Ints
    history_len: Ints
    history_pos: Ints
    history_count: Ints
    r_max: Floats
    r_max_seen: Bools


@dataclass(frozen=True)
class EngineResult:
    """Curves (experiments, episodes), the final tables, and the agent-steps actually taken."""

    curves: Floats
    tables: EngineTables
    training_steps: int
    eval_steps: int


@dataclass(frozen=True)
class RecordedAdvice:
    """Recorded advice (a_h, b_i) per (group, episode, state, k), groups being sessions.

    ``count[g, e, s]`` advice were recorded at s in episode e of group g; ``action[g, e, s, k]``
    and ``b_i[g, e, s, k]`` is the k-th of them. Experiment x replays group ``group[x]``: its
    k-th visit of s in episode e gets advice k, the last one again once they run out, and none
    where ``count`` is 0 or e is beyond the recorded episodes.
    """

    action: Ints
    b_i: Floats
    count: Ints
    group: Ints

    def __post_init__(self) -> None:
        if not (self.action.shape == self.b_i.shape and self.action.ndim == 4
                and self.count.shape == self.action.shape[:3] and self.group.ndim == 1):
            raise ValueError("RecordedAdvice: action, b_i (G, E, S, K), count (G, E, S), "
                             "group (n,) do not fit together")

    @property
    def episodes(self) -> int:
        return int(self.count.shape[1])


class _Recorded:
    """The advice source of run_replay: looks up advice and counts visits per episode."""

    def __init__(self, advice: RecordedAdvice, n: int, n_s: int) -> None:
        if len(advice.group) != n:
            raise ValueError(f"RecordedAdvice.group has {len(advice.group)} entries for {n} "
                             "experiments")
        self.advice = advice
        self.visits: Ints = np.zeros((n, n_s), dtype=np.int64)

    def lookup(self, episode: int, e: Ints, s: Ints) -> tuple[Ints, Floats, Bools]:
        """a_h, b_i and whether there is advice, for experiments e in states s; counts visits."""
        adv = self.advice
        if episode >= adv.episodes:
            none = np.zeros(len(e), dtype=bool)
            return np.zeros(len(e), dtype=np.int64), np.ones(len(e)), none
        g = adv.group[e]
        n = adv.count[g, episode, s]
        k = np.minimum(self.visits[e, s], np.maximum(n - 1, 0))
        self.visits[e, s] += 1
        return adv.action[g, episode, s, k], adv.b_i[g, episode, s, k], n > 0


def advise_many(teacher: SimulatedTeacher, s: Ints, u_wrong: Floats, u_flip: Floats,
                u_b: Floats) -> tuple[Ints, Floats]:
    """SimulatedTeacher.advise for many states at once: advised actions a_h and cues b_i."""
    wrong = teacher.wrong_actions
    if teacher.kind is AdviceKind.CORRECT:
        at_p = np.zeros(s.shape, dtype=bool)
    else:
        at_p = s == teacher.unreliable_state
    pick = np.minimum((u_wrong * len(wrong)).astype(np.int64), len(wrong) - 1)
    action = np.where(at_p, wrong[pick], teacher.correct_action[s])
    certain = np.where(at_p, u_flip < teacher.p_certain_incorrect,
                       u_flip >= teacher.p_uncertain_correct)
    b_i = np.where(certain, 0.8 + 0.2 * u_b, 0.2 * u_b)
    return action.astype(np.int64), b_i


class _Learners:
    """Algorithm 1's tables for n experiments, flat rows exp * S + s, and their decisions."""

    def __init__(self, config: LunaaConfig, tables: Tables, n: int) -> None:
        self.config = config
        valid = np.asarray(tables.valid, dtype=bool)
        n_s, n_a = valid.shape
        self.n_s, self.n_a, n_rows = n_s, n_a, n * n_s
        self.valid = valid
        self.n_valid = valid.sum(axis=1).astype(np.int64)
        # valid_list[s, j]: the j-th possible action of s (padding repeats the last one).
        order = np.argsort(~valid, axis=1, kind="stable").astype(np.int64)
        self.valid_list = np.take_along_axis(
            order, np.minimum(np.arange(n_a)[None, :], np.maximum(self.n_valid - 1, 0)[:, None]),
            axis=1)
        self.Q: Floats = np.tile(np.where(valid, 0.0, -np.inf), (n, 1))  # line 1
        self.H: Floats = np.zeros((n_rows, n_a))
        self.v: Ints = np.zeros(n_rows, dtype=np.int64)  # line 2
        self.b: Floats = np.zeros((n_rows, n_a))
        self.n_advised: Ints = np.zeros((n_rows, n_a), dtype=np.int64)
        self.o: Floats = np.ones((n_rows, n_a))
        self.n_phi = config.n_phi
        self.ring: Ints = np.zeros((n_rows, max(self.n_phi, 1)), dtype=np.int64)
        self.ring_pos: Ints = np.zeros(n_rows, dtype=np.int64)
        self.ring_len: Ints = np.zeros(n_rows, dtype=np.int64)
        self.count: Ints = np.zeros((n_rows, n_a), dtype=np.int64)
        self.r_max: Floats = np.zeros((n, n_s * n_a))
        self.seen: Bools = np.zeros((n, n_s * n_a), dtype=bool)
        self.xi: Bools = np.zeros((n_rows, n_a), dtype=bool)
        self.ind = config.indicators

    # --- trust, Eq. (10) ---------------------------------------------------------------------
    def trust(self, rows: Ints, a: Ints | None = None) -> Floats:
        """t_h(s, a) = min(c, o, b), Eq. (10), for given rows and actions (all actions if None).

        c, Eq. (2): max(0, (N_ah / N_Phi - 0.5) / 0.5), 0 for an empty history (0 / 1 gives that).
        """
        t: Floats = np.ones((len(rows), self.n_a) if a is None else len(rows))
        if "c" in self.ind:
            n_phi = np.maximum(self.ring_len[rows], 1)
            if a is None:
                n_ah = self.count[rows]
                n_phi = n_phi[:, None]
            else:
                n_ah = self.count[rows, a]
            t = np.maximum(0.0, (n_ah / n_phi - 0.5) / 0.5)
        if "r" in self.ind:
            t = np.minimum(t, self.o[rows] if a is None else self.o[rows, a])
        if "b" in self.ind:
            t = np.minimum(t, self.b[rows] if a is None else self.b[rows, a])
        return t

    # --- action selection ----------------------------------------------------------------------
    def advice_module(self, rows: Ints, t_q: float) -> tuple[Ints, Floats]:
        """argmax_a H (ties: larger t_h, then lower index) and the threshold 1 - beta, Eq. (12).

        The advice-module action is taken when ``u_share < threshold``; rows whose H is all zero
        (no advice module action) get threshold -inf, so they never take it.
        """
        h = self.H[rows]
        best = h == h.max(axis=1, keepdims=True)
        t_h_all = self.trust(rows)
        a_h = np.argmax(np.where(best, t_h_all, -np.inf), axis=1)
        t_h = np.take_along_axis(t_h_all, a_h[:, None], axis=1)[:, 0]
        beta = np.maximum(1.0 - t_h, t_q)
        has = np.any(h != 0.0, axis=1)
        return a_h.astype(np.int64), np.where(has, 1.0 - beta, -np.inf)

    def epsilon(self, rows: Ints) -> Floats:
        """epsilon = 1 / sqrt(v(s)), Eq. (13); 1 for an unvisited state."""
        v = self.v[rows]
        return np.where(v <= 0, 1.0, 1.0 / np.sqrt(np.maximum(v, 1)))

    def random_action(self, s: Ints, u_action: Floats) -> Ints:
        """valid[int(u * n_valid)]: a uniformly random possible action in s."""
        j = (u_action * self.n_valid[s]).astype(np.int64)
        out: Ints = self.valid_list[s, j]
        return out

    def epsilon_greedy(self, rows: Ints, s: Ints, u: Floats) -> Ints:
        """epsilon-greedy on Q, Eq. (13); argmax ties -> lowest index. ``u`` is (k, N_UNIFORMS)."""
        greedy = np.argmax(self.Q[rows], axis=1)
        explore = u[:, U_EPS] < self.epsilon(rows)
        return np.where(explore, self.random_action(s, u[:, U_ACTION]), greedy)

    # --- learning from advice ------------------------------------------------------------------
    def receive_advice(self, rows: Ints, s: Ints, a_h: Ints, b_i: Floats) -> None:
        """Algorithm 1 lines 9-10 for distinct rows: xi, H (9), b (8) and Phi (2)."""
        if not np.all(self.valid[s, a_h]):
            bad = int(np.flatnonzero(~self.valid[s, a_h])[0])
            raise ValueError(f"advised action {int(a_h[bad])} is not possible in state "
                             f"{int(s[bad])}")
        if not self.config.uses_b:
            b_i = np.ones_like(b_i)
        self.xi[rows, a_h] = True
        self.H[rows, a_h] += np.minimum(self.config.h_increment_cap, b_i)
        self.n_advised[rows, a_h] += 1
        alpha_b = 1.0 / np.minimum(self.n_advised[rows, a_h], _ALPHA_B_CAP)
        self.b[rows, a_h] = (1.0 - alpha_b) * self.b[rows, a_h] + alpha_b * b_i
        if self.n_phi > 0:
            pos = self.ring_pos[rows]
            full = self.ring_len[rows] == self.n_phi
            self.count[rows, self.ring[rows, pos]] -= full  # the oldest advice drops out
            self.ring[rows, pos] = a_h
            self.count[rows, a_h] += 1
            self.ring_pos[rows] = (pos + 1) % self.n_phi
            self.ring_len[rows] = np.minimum(self.ring_len[rows] + 1, self.n_phi)

    def end_episode(self, r_xi: Floats) -> None:
        """Algorithm 1 lines 26-29: R_max of the advised pairs, then o by Eq. (3) for them."""
        n = len(r_xi)
        xi = self.xi.reshape(n, -1)
        if not xi.any():
            return
        rx = r_xi[:, None]
        self.r_max = np.where(xi & (~self.seen | (rx > self.r_max)), rx, self.r_max)
        self.seen |= xi
        lo = np.where(self.seen, self.r_max, np.inf).min(axis=1, keepdims=True)
        hi = np.where(self.seen, self.r_max, -np.inf).max(axis=1, keepdims=True)
        spread = hi > lo
        o = np.where(spread, (self.r_max - lo) / np.where(spread, hi - lo, 1.0), 1.0)
        flat_o = self.o.reshape(n, -1)
        flat_o[xi] = o[xi]
        self.xi[:] = False

    def result_tables(self, n: int) -> EngineTables:
        n_s, n_a = self.n_s, self.n_a
        return EngineTables(
            Q=self.Q.reshape(n, n_s, n_a), H=self.H.reshape(n, n_s, n_a),
            v=self.v.reshape(n, n_s), b=self.b.reshape(n, n_s, n_a),
            n_advised=self.n_advised.reshape(n, n_s, n_a), o=self.o.reshape(n, n_s, n_a),
            history=self.ring.reshape(n, n_s, -1), history_len=self.ring_len.reshape(n, n_s),
            history_pos=self.ring_pos.reshape(n, n_s),
            history_count=self.count.reshape(n, n_s, n_a),
            r_max=self.r_max.reshape(n, n_s, n_a), r_max_seen=self.seen.reshape(n, n_s, n_a))


def _train_episode(lrn: _Learners, tables: Tables, teacher: SimulatedTeacher | _Recorded,
                   block: Floats, advising: bool, t_q: float,
                   module: tuple[Ints, Floats] | None, episode: int = 0) -> tuple[Floats, int]:
    """One training episode of every experiment in lockstep (lines 5-25); returns R_xi, steps.

    ``module`` is ``advice_module`` of every row with this episode's t_q: without advice, H and
    the indicators do not change during the episode, so it is tabulated once. With recorded
    advice (``teacher`` a :class:`_Recorded`) a state without advice acts on the shared-control
    policy of the tables as they are at that step.
    """
    if isinstance(teacher, _Recorded):
        teacher.visits[:] = 0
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
        if advising and isinstance(teacher, _Recorded):
            a = _recorded_step(lrn, teacher, episode, e, rows, s, u, t_q)
        elif advising and isinstance(teacher, SimulatedTeacher):  # lines 8-12
            a_h, b_i = advise_many(teacher, s, u[:, U_TEACHER], u[:, U_FLIP], u[:, U_B])
            lrn.receive_advice(rows, s, a_h, b_i)
            a = a_h
            if cfg.reject_advice:
                p_reject = np.maximum(1.0 - lrn.trust(rows, a_h), t_q)  # Eq. (14)
                rejected = u[:, U_REJECT] < p_reject
                if rejected.any():
                    a = np.where(rejected, lrn.epsilon_greedy(rows, s, u), a_h)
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


def _recorded_step(lrn: _Learners, source: _Recorded, episode: int, e: Ints, rows: Ints,
                   s: Ints, u: Floats, t_q: float) -> Ints:
    """One advising step on recorded advice: lines 8-12 where there is advice, else 13-20."""
    a_h, b_i, has = source.lookup(episode, e, s)
    a: Ints = np.empty(len(e), dtype=np.int64)
    if has.any():
        r, sh, ah, uh = rows[has], s[has], a_h[has], u[has]
        lrn.receive_advice(r, sh, ah, b_i[has])
        act = ah
        if lrn.config.reject_advice:
            p_reject = np.maximum(1.0 - lrn.trust(r, ah), t_q)  # Eq. (14)
            rejected = uh[:, U_REJECT] < p_reject
            if rejected.any():
                act = np.where(rejected, lrn.epsilon_greedy(r, sh, uh), ah)
        a[has] = act
    no = ~has
    if no.any():
        r, un = rows[no], u[no]
        act = lrn.epsilon_greedy(r, s[no], un)
        a_mod, threshold = lrn.advice_module(r, t_q)
        a[no] = np.where(un[:, U_SHARE] < threshold, a_mod, act)
    return a


def _evaluate(lrn: _Learners, tables: Tables, block: Floats, explore: bool,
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
    return _run(config, [env.tables], None, teacher, spec, seeds, env.max_steps, on_episode)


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
    return _run(config, episode_tables, eval_tables, _Recorded(advice, len(seeds),
                                                               first.valid.shape[0]),
                spec, seeds, m, on_episode)


def _run(config: LunaaConfig, episode_tables: Sequence[Tables],
         eval_tables: Sequence[Tables] | None, teacher: SimulatedTeacher | _Recorded,
         spec: RunSpec, seeds: Sequence[np.random.SeedSequence], m: int,
         on_episode: Callable[[int], None] | None) -> EngineResult:
    if spec.eval_runs < 1:
        raise ValueError(f"eval_runs must be at least 1, got {spec.eval_runs}")
    if spec.episodes < 0:
        raise ValueError(f"episodes must not be negative, got {spec.episodes}")
    tables = episode_tables[0]
    runs, n = spec.eval_runs, len(seeds)
    rngs = [np.random.default_rng(c) for c in seeds]
    lrn = _Learners(config, tables, n)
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
                                     teacher, train_block, advising, _t_q(config, episode),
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
