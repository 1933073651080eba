"""Algorithm 1 compiled with numba: one episode of every experiment, training then evaluation.

The engine's inner loops (engine.py sets them up). Each function is one piece of Algorithm 1 on
experiment x's tables ``[x, s, a]``, written with the expressions (and so the floating-point
results) of LunaaAgent and the reference loop. The uniforms come from each experiment's PCG64
stream (pcg64.py), read at the positions of the reference's blocks: a training episode is one
block of M rows of N_UNIFORMS, its evaluation ``eval_runs`` such blocks; a uniform no decision
needs is skipped, not generated.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from services.learner import pcg64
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
from services.learner.pcg64 import jump, output, read, step
from services.robot_sim.gridworld import REWARD_TRUNCATED

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]
U64 = NDArray[np.uint64]

# The evaluation reads row 0 of a run from U_SHARE to U_START in one go, then only forwards.
if not U_SHARE < U_EPS < U_ACTION < U_START == N_UNIFORMS - 1:
    raise ImportError("kernels.run_episode needs agent.py's uniform columns in this order")

SIMULATED, RECORDED = 0, 1
"""AdviceArrays.kind: the simulated teacher, or recorded sessions."""
ERR_INVALID_ADVICE = -1
"""Status of run_episode: an advised action is not possible; ``err`` holds (s, a_h)."""


class Tables(NamedTuple):
    """The tables of Algorithm 1 of every experiment, ``[exp, s, a]`` (engine.EngineTables).

    ``history`` is Phi(s) as a ring buffer ``[exp, s, N_Phi]``: its ``history_len[exp, s]``
    stored entries start at ``history_pos`` minus ``history_len`` (mod N_Phi), oldest first;
    ``history_count[exp, s, a]`` counts a in it. ``r_max`` is valid where ``r_max_seen``.
    ``xi`` marks the pairs advised in the running episode (all False between episodes).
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
    xi: Bools


class Params(NamedTuple):
    """LunaaConfig as plain numbers, and the RunSpec parts the kernels need."""

    gamma: float
    alpha: float
    n_phi: int
    h_increment_cap: float
    alpha_b_cap: int
    uses_advice: bool
    uses_b: bool
    use_c: bool
    use_r: bool
    use_b: bool
    reject_advice: bool
    eval_explore: bool
    m: int
    eval_runs: int


class MDP(NamedTuple):
    """Tables of the MDP: training episode e on ``[e % T]`` of the ``train_*`` stacks,
    evaluation run j on ``[j % T']`` of the ``eval_*`` ones; start states of every training
    table (``starts[t, :n_starts[t]]``; evaluation uses row 0); possible actions per state."""

    train_next: Ints
    train_reward: Floats
    train_terminal: Bools
    eval_next: Ints
    eval_reward: Floats
    eval_terminal: Bools
    starts: Ints
    n_starts: Ints
    valid: Bools
    valid_list: Ints
    n_valid: Ints


class AdviceArrays(NamedTuple):
    """An advice source as arrays (advice_source.py builds them). SIMULATED: the teacher's
    correct action per state, its wrong actions at the unreliable state (-1: none) and its
    error rates. RECORDED: RecordedAdvice's arrays and a visit counter ``[x, s]``."""

    kind: int
    correct_action: Ints
    wrong_actions: Ints
    unreliable_state: int
    p_uncertain_correct: float
    p_certain_incorrect: float
    action: Ints
    b_i: Floats
    n_recorded: Ints
    group: Ints
    visits: Ints


# --- indicators and decisions -------------------------------------------------------------
# Every numba call that takes arrays costs a reference-count update per array (inlined or not,
# about 10 ns each), more than most of these functions' work. So the per-step functions take
# scalars, the ones that take arrays run once per episode or per training step, and the
# evaluation steps (about 98 % of all steps) call none of the latter.
@njit(cache=True, inline="always")
def trust(n_ah: int, n_phi: int, o: float, b: float, p: Params) -> float:
    """t_h(s, a) = min(c, o, b), Eq. (10); c = max(0, (N_ah / N_Phi - 0.5) / 0.5), Eq. (2),
    with N_Phi = max(stored advice, 1) (0 for an empty history)."""
    th = 1.0
    if p.use_c:
        th = max(0.0, (n_ah / max(n_phi, 1) - 0.5) / 0.5)
    if p.use_r:
        th = min(th, o)
    if p.use_b:
        th = min(th, b)
    return th


@njit(cache=True)
def advice_module(H: Floats, count: Ints, ring_len: Ints, o: Floats, b: Floats, p: Params,
                  x: int, s_from: int, s_to: int, t_q: float, a_mod: Ints, threshold: Floats
                  ) -> None:
    """For s in [s_from, s_to): argmax_a H (ties: larger t_h, then lower index) into
    ``a_mod[s]`` and the threshold 1 - beta of Eq. (12) into ``threshold[s]``; (-1, -inf)
    where H(s, .) is all zero (no advice-module action)."""
    n_a = H.shape[2]
    for s in range(s_from, s_to):
        h_max, has = H[x, s, 0], False
        for a in range(n_a):
            h = H[x, s, a]
            has = has or h != 0.0
            h_max = max(h_max, h)
        a_mod[s], threshold[s] = -1, -np.inf
        if not has:
            continue
        a_h, t_h = -1, -np.inf
        for a in range(n_a):
            if H[x, s, a] == h_max:
                ta = trust(count[x, s, a], ring_len[x, s], o[x, s, a], b[x, s, a], p)
                if ta > t_h:
                    a_h, t_h = a, ta
        beta = max(1.0 - t_h, t_q)
        a_mod[s], threshold[s] = a_h, 1.0 - beta


@njit(cache=True, inline="always")
def epsilon(v: int) -> float:
    """epsilon = 1 / sqrt(v(s)), Eq. (13); 1 for an unvisited state."""
    return 1.0 if v <= 0 else 1.0 / np.sqrt(float(v))


@njit(cache=True)
def greedy(Q: Floats, x: int, s: int) -> int:
    """argmax_a Q(s, a), ties to the lowest index (impossible actions are -inf)."""
    best = 0
    for a in range(1, Q.shape[2]):
        if Q[x, s, a] > Q[x, s, best]:
            best = a
    return best


@njit(cache=True)
def q_max(Q: Floats, x: int, s: int) -> float:
    """max_a Q(s, a), the bootstrap of Eq. (1)."""
    out: float = Q[x, s, 0]
    for a in range(1, Q.shape[2]):
        out = max(out, Q[x, s, a])
    return out


@njit(cache=True)
def epsilon_greedy(Q: Floats, v: Ints, valid_list: Ints, n_valid: Ints, x: int, s: int,
                   u_eps: float, u_action: float) -> int:
    """epsilon-greedy on Q, Eq. (13): a random possible action, else argmax Q."""
    if u_eps < epsilon(v[x, s]):
        return int(valid_list[s, int(u_action * n_valid[s])])
    return greedy(Q, x, s)


# --- learning from advice -------------------------------------------------------------------
@njit(cache=True)
def advice(adv: AdviceArrays, x: int, episode: int, s: int, u_teacher: float, u_flip: float,
           u_b: float) -> tuple[bool, int, float]:
    """Algorithm 1 line 8: whether there is advice at s, and which (a_h, b_i).

    SIMULATED: SimulatedTeacher.advise on the step's uniforms. RECORDED: the k-th recorded
    advice at the k-th visit of s in this episode, the last one again once they run out."""
    if adv.kind == SIMULATED:
        if s == adv.unreliable_state:
            n_wrong = len(adv.wrong_actions)
            a_h = adv.wrong_actions[min(int(u_teacher * n_wrong), n_wrong - 1)]
            certain = u_flip < adv.p_certain_incorrect
        else:
            a_h = adv.correct_action[s]
            certain = u_flip >= adv.p_uncertain_correct
        return True, int(a_h), 0.8 + 0.2 * u_b if certain else 0.2 * u_b
    if episode >= adv.n_recorded.shape[1]:
        return False, 0, 1.0
    g = adv.group[x]
    n = adv.n_recorded[g, episode, s]
    k = min(adv.visits[x, s], max(n - 1, 0))
    adv.visits[x, s] += 1
    return n > 0, int(adv.action[g, episode, s, k]), adv.b_i[g, episode, s, k]


@njit(cache=True)
def receive_advice(t: Tables, p: Params, x: int, s: int, a_h: int, b_i: float) -> None:
    """Algorithm 1 lines 9-10: xi, H (9), b (8) and Phi (2); b_i = 1 without indicator b."""
    if not p.uses_b:
        b_i = 1.0
    t.xi[x, s, a_h] = True
    t.H[x, s, a_h] += min(p.h_increment_cap, b_i)
    t.n_advised[x, s, a_h] += 1
    alpha_b = 1.0 / min(t.n_advised[x, s, a_h], p.alpha_b_cap)
    t.b[x, s, a_h] = (1.0 - alpha_b) * t.b[x, s, a_h] + alpha_b * b_i
    if p.n_phi > 0:
        pos = t.history_pos[x, s]
        if t.history_len[x, s] == p.n_phi:
            t.history_count[x, s, t.history[x, s, pos]] -= 1  # the oldest advice drops out
        t.history[x, s, pos] = a_h
        t.history_count[x, s, a_h] += 1
        t.history_pos[x, s] = (pos + 1) % p.n_phi
        t.history_len[x, s] = min(t.history_len[x, s] + 1, p.n_phi)


@njit(cache=True)
def end_episode(r_max: Floats, seen: Bools, o: Floats, xi: Bools, x: int, r_xi: float) -> None:
    """Algorithm 1 lines 26-29: R_max of the advised pairs, then o by Eq. (3) for them."""
    n_s, n_a = xi.shape[1], xi.shape[2]
    advised = False
    for s in range(n_s):
        for a in range(n_a):
            if xi[x, s, a]:
                advised = True
                if not seen[x, s, a] or r_xi > r_max[x, s, a]:
                    r_max[x, s, a] = r_xi
                seen[x, s, a] = True
    if not advised:
        return
    lo, hi = np.inf, -np.inf
    for s in range(n_s):
        for a in range(n_a):
            if seen[x, s, a]:
                lo = min(lo, r_max[x, s, a])
                hi = max(hi, r_max[x, s, a])
    for s in range(n_s):
        for a in range(n_a):
            if xi[x, s, a]:
                o[x, s, a] = (r_max[x, s, a] - lo) / (hi - lo) if hi > lo else 1.0
                xi[x, s, a] = False


# --- one episode of every experiment --------------------------------------------------------
def _keyed_on(dependencies: str) -> Any:
    """run_episode, compiled and cached (numba ``cache=True``) under a key that includes
    ``dependencies``. Numba's cache notices changes of this file only, while run_episode also
    bakes in pcg64.py (inlined) and the constants it imports; a closure variable is part of the
    cache key, so a change there compiles anew instead of running stale code."""

    def run_episode(t: Tables, p: Params, mdp: MDP, adv: AdviceArrays, st: U64, small: U64,
                    episode: int, advising: bool, t_q: float, t_q_next: float, curves: Floats,
                    err: Ints) -> tuple[int, int]:
        """Episode ``episode`` of every experiment: train (lines 5-25), end it (26-30), evaluate
        with the next episode's t_q into ``curves[:, episode]``. Training and evaluation steps,
        or (ERR_INVALID_ADVICE, 0) with ``err`` = (s, a_h).

        Training reads every row of its block it reaches; evaluation tabulates the shared-control
        policy (Eq. 13) per state once (the tables are frozen) and reads only the uniforms its
        decisions need: U_SHARE where there is an advice-module action, U_EPS and U_ACTION when
        exploring. Returns are summed in the reference's order, step by step, run by run. Every
        jump over unread uniforms is shorter than ``len(small)`` = (M + 2) * N_UNIFORMS."""
        if not dependencies:  # the closure variable that keys the cache (always true)
            return 0, 0
        Q, v, valid, valid_list, n_valid = t.Q, t.v, mdp.valid, mdp.valid_list, mdp.n_valid
        starts, n_starts = mdp.starts, mdp.n_starts
        tab = episode % mdp.train_next.shape[0]
        next_state, reward, terminal = (mdp.train_next[tab], mdp.train_reward[tab],
                                        mdp.train_terminal[tab])
        ev_next, ev_reward, ev_terminal = mdp.eval_next, mdp.eval_reward, mdp.eval_terminal
        n_x, n_s = v.shape[0], v.shape[1]
        m, runs, n_tables = p.m, p.eval_runs, ev_next.shape[0]
        block = m * N_UNIFORMS
        row = np.empty(N_UNIFORMS)
        a_mod = np.empty(n_s, dtype=np.int64)
        threshold = np.empty(n_s)
        best = np.empty(n_s, dtype=np.int64)
        eps = np.empty(n_s)
        train_steps, eval_steps = 0, 0
        for x in range(n_x):
            hi, lo, ih, il = st[x, 0], st[x, 1], st[x, 2], st[x, 3]  # x's stream
            # --- training, lines 5-25 ---------------------------------------------------------
            if advising and adv.kind == RECORDED:
                adv.visits[x, :] = 0
            s, r_xi, steps = -1, 0.0, 0
            for i in range(m):  # line 6
                for j in range(N_UNIFORMS):
                    hi, lo = step(hi, lo, ih, il)
                    row[j] = output(hi, lo)
                if i == 0:
                    s = starts[tab, int(row[U_START] * n_starts[tab])]  # line 5
                steps += 1
                v[x, s] += 1  # line 7
                a = -1
                if advising:
                    has, a_h, b_i = advice(adv, x, episode, s, row[U_TEACHER], row[U_FLIP],
                                           row[U_B])  # line 8
                    if has:
                        if not valid[s, a_h]:
                            err[0], err[1] = s, a_h
                            return ERR_INVALID_ADVICE, 0
                        receive_advice(t, p, x, s, a_h, b_i)  # lines 9-10
                        a = a_h
                        if p.reject_advice:  # line 11, Eq. (14)
                            th = trust(t.history_count[x, s, a_h], t.history_len[x, s],
                                       t.o[x, s, a_h], t.b[x, s, a_h], p)
                            if row[U_REJECT] < max(1.0 - th, t_q):
                                # Rejected: the agent "instead follows its learned policy".
                                a = epsilon_greedy(Q, v, valid_list, n_valid, x, s, row[U_EPS],
                                                   row[U_ACTION])
                if a < 0 and p.uses_advice:  # lines 13-17, Eq. (12)
                    advice_module(t.H, t.history_count, t.history_len, t.o, t.b, p, x, s, s + 1,
                                  t_q, a_mod, threshold)
                    if row[U_SHARE] < threshold[s]:
                        a = a_mod[s]
                if a < 0:  # line 19, Eq. (13)
                    a = epsilon_greedy(Q, v, valid_list, n_valid, x, s, row[U_EPS], row[U_ACTION])
                s2 = next_state[s, a]  # line 22
                r = reward[s, a]
                term = terminal[s, a]
                if i == m - 1 and not term:
                    r = REWARD_TRUNCATED
                # line 23, Eq. (1): same expression order as LunaaAgent.update_q.
                target = r if term else r + p.gamma * q_max(Q, x, s2)
                q = Q[x, s, a]
                Q[x, s, a] = q + p.alpha * (target - q)
                r_xi += r  # line 24
                if term:
                    break
                s = s2
            hi, lo = jump(hi, lo, ih, il, (m - steps) * N_UNIFORMS, small)  # the unread rows
            train_steps += steps
            end_episode(t.r_max, t.r_max_seen, t.o, t.xi, x, r_xi)  # lines 26-30
            # --- evaluation on the frozen tables ---------------------------------------------
            for s in range(n_s):
                best[s] = greedy(Q, x, s)
                eps[s] = epsilon(v[x, s])
                a_mod[s], threshold[s] = -1, -np.inf
            if p.uses_advice:
                advice_module(t.H, t.history_count, t.history_len, t.o, t.b, p, x, 0, n_s,
                              t_q_next, a_mod, threshold)
            pos, total = 0, 0.0  # pos: the next unread position of this evaluation's uniforms
            for run in range(runs):
                et, base = run % n_tables, run * block
                hi, lo = jump(hi, lo, ih, il, base + U_SHARE - pos, small)
                for j in range(U_SHARE, N_UNIFORMS):  # row 0 from U_SHARE to U_START
                    hi, lo = step(hi, lo, ih, il)
                    row[j] = output(hi, lo)
                pos = base + N_UNIFORMS
                s = starts[0, int(row[U_START] * n_starts[0])]
                for i in range(m):
                    at = base + i * N_UNIFORMS
                    a = -1
                    if threshold[s] > -np.inf:
                        if i > 0:
                            hi, lo, row[U_SHARE] = read(hi, lo, ih, il, at + U_SHARE - pos, small)
                            pos = at + U_SHARE + 1
                        if row[U_SHARE] < threshold[s]:
                            a = a_mod[s]
                    if a < 0:
                        a = best[s]
                        if p.eval_explore:
                            if i > 0:
                                hi, lo, row[U_EPS] = read(hi, lo, ih, il, at + U_EPS - pos, small)
                                pos = at + U_EPS + 1
                            if row[U_EPS] < eps[s]:
                                if i > 0:
                                    hi, lo, row[U_ACTION] = read(hi, lo, ih, il,
                                                                 at + U_ACTION - pos, small)
                                    pos = at + U_ACTION + 1
                                a = valid_list[s, int(row[U_ACTION] * n_valid[s])]
                    r = ev_reward[et, s, a]
                    term = ev_terminal[et, s, a]
                    if i == m - 1 and not term:
                        r = REWARD_TRUNCATED
                    total += r
                    eval_steps += 1
                    if term:
                        break
                    s = ev_next[et, s, a]
            hi, lo = jump(hi, lo, ih, il, runs * block - pos, small)
            st[x, 0], st[x, 1] = hi, lo
            curves[x, episode] = total / runs
        return train_steps, eval_steps

    return njit(cache=True)(run_episode)


def _dependencies() -> str:
    """Fingerprint of what run_episode depends on outside this file."""
    constants = (N_UNIFORMS, U_ACTION, U_B, U_EPS, U_FLIP, U_REJECT, U_SHARE, U_START, U_TEACHER,
                 REWARD_TRUNCATED)
    text = Path(pcg64.__file__).read_bytes() + repr(constants).encode()
    return hashlib.sha256(text).hexdigest()


run_episode = _keyed_on(_dependencies())
