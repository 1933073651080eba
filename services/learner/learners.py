"""Algorithm 1's tables for many experiments at once, one row per (experiment, state).

The state of the vectorised engine (engine.py): every per-experiment table is stored flat,
``Q[exp * S + s, a]``, and :meth:`Learners.result_tables` gives them back as ``[exp, s, a]``.
Each method is one piece of Algorithm 1 for a set of rows, on the same expressions (and so the
same floating-point results) as LunaaAgent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.learner.agent import U_ACTION, U_EPS
from services.learner.config import LunaaConfig
from services.learner.indicators import ALPHA_B_CAP
from services.robot_sim.gridworld import Tables

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]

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


class Learners:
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
        alpha_b = 1.0 / np.minimum(self.n_advised[rows, a_h], ALPHA_B_CAP)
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
