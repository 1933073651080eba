"""Per-episode internals at the unreliable state P, for explaining docs/REPRODUCTION.md's misses.

Runs the reference loop (services/learner/reference.py) with the random streams of
``lunaa gridworld run`` (same root seed, same blocks; the evaluation blocks are drawn but not
played) and, after every training episode, records at P (means over the experiments):

- ``visit_P``: fraction of training episodes that visit P; ``advice_P``: advices given at P;
  ``reject_rate_P``: rejected / given there; ``p_reject_P``: mean p_reject (Eq. 14) at P;
- ``t_h_wrong``, ``o_wrong``, ``b_wrong``: t_h, o, b of the wrong action at P after the
  episode; ``rmax_wrong_pos``: fraction of experiments whose R_max(P, wrong) > 0 (a goal
  return); ``t_q``;
- ``p_wrong_eval``: probability that the evaluation policy (Eq. 13, greedy Q part) takes the
  wrong action at P;
- ``exp_return``: the exact expected evaluation return of the agent's evaluation policy
  (finite-horizon DP over its stochastic policy, mean over start states): the noise-free
  version of the curve's point; ``exp_return_fixP``: the same with P's action replaced by
  the optimal one; ``loss_P`` = their difference; ``above``/``above_fixP``: fraction of
  experiments whose expected return is >= the primary threshold (90 % of the optimum);
- ``exp_return_fixOther``: the expected return with every state *other* than P replaced by
  the optimal action and P keeping the agent's mix: what P alone allows (its convergence is
  the episode from which P's residual alone stays within the margin); ``cost_P_alone`` = the
  optimum minus it;
- ``exp_return_Q``: the same for the greedy Q policy alone (what the agent has learned
  itself, the evaluation policy once t_q = 1); ``exp_return_Q_fixP``: the greedy Q policy
  with P's action replaced by the optimal one (what the Q of the other states gives);
- ``q_opt_other``: fraction of the start states other than P whose greedy Q action is an
  optimal one (ties kept, ``optimal_actions``); ``q_opt_via_P`` / ``q_opt_not_via_P``: the
  same over the start states whose optimal path (the teacher's correct actions) passes P /
  does not; ``exp_return_Q_fixViaP``: the greedy Q policy with P and the states whose optimal
  path passes P set to the optimal action (what the Q of the states off P's paths gives);
  ``untried_via_P``: fraction of those states whose greedy Q action was never updated (Q still
  the initial 0, which beats every tried action while their values are below 0);
  ``v_via_P``: their mean visits (exploration there is 1/sqrt(v));
- ``q_best_P``: fraction of experiments whose greedy Q action at P is the optimal one;
  ``v_P``: visits of P so far (Algorithm 1 line 7);
- ``reject_rate_other``: rejected / given advice in the states other than P (correct advice);
  ``follow_other``: mean over the start states other than P of the probability that the
  evaluation policy takes the advice module's action there (1 - beta; 0 without advice);
  ``o_other``: mean o of the advice module's action over the advised start states other than
  P (t_h for LUNAA-CR, whose c is 1 under consistent advice); ``rmax_min`` / ``rmax_max``: the
  lowest and highest R_max, between which Eq. (3) normalises;
- per variant, the median episodes to convergence (primary criterion) of each noise-free
  curve in ``CONV_CURVES``, and per seed Conover's p between the variants on each of them
  (the JSON keeps the per-experiment values under ``convergence``); for
  ``exp_return_fixOther`` also ``settled_fixOther``, the episode from which that curve stays
  at or above the threshold to the end (P's residual alone stays within the margin; the
  primary criterion's first window can come before P is first advised);
- per variant with advice, the experiments split by whether R_max(P, wrong) is a goal return
  after the advice episodes (``split``): how many, their noise-free median episodes to
  convergence, with P fixed and with every other state fixed, their mean P(wrong action at P)
  in evaluation over the episodes between the advice and the first with t_q = 1;
- per layout, ``cost_curve``: the expected return of the optimal policy whose action at P is
  the wrong one with probability p, and the largest p that stays at the threshold
  (``p_tolerated``): how much a wrong action at P costs in that layout.

    .venv/bin/python bench/diagnose_gridworld.py --layout services/robot_sim/layouts/fire.txt \\
        --advice consistent --wrong-action up --variants policy,t-sc,lunaa-cr,lunaa-bcr \\
        --seeds 1,2,3 --json results/diag/fire.json

Prints one table per variant at a few episodes. No timings; figures go to docs/REPRODUCTION.md.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from services.learner.agent import (
    N_UNIFORMS,
    U_B,
    U_FLIP,
    U_START,
    U_TEACHER,
    LunaaAgent,
    Uniforms,
)
from services.learner.config import variant_config
from services.learner.reference import RunSpec, start_state
from services.reproduction.runs import (
    Setting,
    build_world,
    convergence_threshold,
    episodes_to_convergence,
    group_statistics,
    optimal_expected_return,
    parse_action,
)
from services.robot_sim.gridworld import GridWorldEnv, optimal_actions
from services.robot_sim.teacher import SimulatedTeacher

WINDOW = 5  # the primary criterion's consecutive evaluation points
FIELDS = ("visit_P", "advice_P", "reject_rate_P", "p_reject_P", "t_h_wrong", "o_wrong",
          "b_wrong", "rmax_wrong_pos", "t_q", "p_wrong_eval", "exp_return", "exp_return_fixP",
          "loss_P", "above", "above_fixP", "reject_rate_other", "exp_return_Q",
          "q_best_P", "v_P", "exp_return_fixOther", "cost_P_alone", "exp_return_Q_fixP",
          "q_opt_other", "q_opt_via_P", "q_opt_not_via_P", "exp_return_Q_fixViaP",
          "untried_via_P", "v_via_P", "follow_other", "o_other", "rmax_min", "rmax_max")
#: Noise-free curves whose episodes to convergence are computed per experiment.
CONV_CURVES = ("exp_return", "exp_return_fixP", "exp_return_fixOther", "exp_return_Q",
               "exp_return_Q_fixP", "exp_return_Q_fixViaP")
COST_PS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0)


def eval_policy(agent: LunaaAgent, follow: np.ndarray | None = None) -> np.ndarray:
    """pi[s, a] of the evaluation policy: advice module with 1 - beta, greedy Q with beta.

    ``follow``, if given, receives 1 - beta per state (0 where the advice module is empty)."""
    n_s, n_a = agent.Q.shape
    pi = np.zeros((n_s, n_a))
    for s in range(n_s):
        greedy = int(np.argmax(agent.Q[s]))
        a_h = agent.advice_module_action(s) if agent.config.uses_advice else None
        if a_h is None:
            pi[s, greedy] = 1.0
            continue
        beta = max(1.0 - agent.t_h(s, a_h), agent.t_q)
        if follow is not None:
            follow[s] = 1.0 - beta
        pi[s, a_h] += 1.0 - beta
        pi[s, greedy] += beta
    return pi


def expected_return(env: GridWorldEnv, pi: np.ndarray) -> float:
    """Exact mean over start states of the expected undiscounted return under ``pi``."""
    t = env.tables
    v = np.sum(pi * np.where(t.terminal, t.reward, 0.0), axis=1)  # last step: truncation pays 0
    for _ in range(t.max_steps - 1):
        v = np.sum(pi * np.where(t.terminal, t.reward, t.reward + v[t.next_state]), axis=1)
    return float(v[t.start_states].mean())


def wrong_at_P_policy(env: GridWorldEnv, teacher: SimulatedTeacher, wrong: int,
                      p: float) -> np.ndarray:
    """The teacher's optimal policy, except that P takes ``wrong`` with probability ``p``."""
    P = env.layout.unreliable_state
    pi = np.zeros(env.tables.next_state.shape)
    pi[np.arange(len(pi)), teacher.correct_action] = 1.0
    pi[P] = 0.0
    pi[P, teacher.correct_action[P]] = 1.0 - p
    pi[P, wrong] += p
    return pi


def states_via_P(env: GridWorldEnv, teacher: SimulatedTeacher) -> list[int]:
    """Start states other than P whose optimal path (the teacher's correct actions) passes P."""
    P, t = env.layout.unreliable_state, env.tables
    out = []
    for s0 in (int(s) for s in t.start_states if s != P):
        s = s0
        for _ in range(t.max_steps):
            a = int(teacher.correct_action[s])
            if t.terminal[s, a]:
                break
            s = int(t.next_state[s, a])
            if s == P:
                out.append(s0)
                break
    return out


def cost_curve(setting: Setting, threshold: float) -> dict[str, Any]:
    """Expected return when only P errs, with probability p, and the largest p tolerated."""
    env, teacher = build_world(setting)
    wrong = parse_action(setting.wrong_action)
    curve = {p: expected_return(env, wrong_at_P_policy(env, teacher, wrong, p)) for p in COST_PS}
    lo, hi = 0.0, 1.0  # bisection on a return that falls monotonically with p
    if expected_return(env, wrong_at_P_policy(env, teacher, wrong, 1.0)) >= threshold:
        lo = 1.0
    else:
        for _ in range(40):
            mid = (lo + hi) / 2
            ok = expected_return(env, wrong_at_P_policy(env, teacher, wrong, mid)) >= threshold
            lo, hi = (mid, hi) if ok else (lo, mid)
    return {"returns": curve, "p_tolerated": lo}


def run_one(variant: str, setting: Setting, threshold: float) -> dict[str, np.ndarray]:
    env, teacher = build_world(setting)
    teacher_: SimulatedTeacher = teacher
    config = variant_config(variant, reject_advice=setting.reject_advice)
    spec: RunSpec = setting.spec()
    P = env.layout.unreliable_state
    wrong = parse_action(setting.wrong_action)
    best_P = int(teacher_.correct_action[P])
    optimum = optimal_expected_return(env.tables)
    pi_opt = np.zeros(env.tables.next_state.shape)
    pi_opt[np.arange(len(pi_opt)), teacher_.correct_action] = 1.0
    optimal = optimal_actions(env.tables)
    others = [int(s) for s in env.tables.start_states if s != P]
    via = states_via_P(env, teacher_)
    not_via = [o for o in others if o not in via]
    M = env.max_steps
    out = {f: np.zeros((setting.experiments, spec.episodes)) for f in FIELDS}
    children = np.random.SeedSequence(setting.seed).spawn(setting.experiments)
    for k, child in enumerate(children):
        rng = np.random.default_rng(child)
        agent = LunaaAgent(config, env.tables.valid)
        while agent.episode < spec.episodes:
            e = agent.episode
            block = rng.random((M, N_UNIFORMS))
            s, _ = env.reset(options={"state": start_state(env, block[0, U_START])})
            i, r_xi, done = 0, 0.0, False
            visited = given = rejected = given_other = rejected_other = 0
            p_rej: list[float] = []
            while not done and i < M:
                row = block[i]
                advice = None
                if config.uses_advice and e < spec.advice_episodes:
                    adv = teacher_.advise(s, row[U_TEACHER], row[U_FLIP], row[U_B])
                    advice = (adv.action, adv.b_i)
                d = agent.act(s, Uniforms.from_row(row), advice)
                if s == P:
                    visited = 1
                    if advice is not None:
                        given += 1
                        rejected += int(d.rejected)
                        if d.p_reject is not None:
                            p_rej.append(d.p_reject)
                elif advice is not None:
                    given_other += 1
                    rejected_other += int(d.rejected)
                s2, r, terminated, truncated, _ = env.step(d.action)
                agent.update_q(s, d.action, r, s2, terminated)
                s, r_xi, i = s2, r_xi + r, i + 1
                done = terminated or truncated
            agent.end_episode(r_xi)
            rng.random((spec.eval_runs, M, N_UNIFORMS))  # keep the CLI's random stream
            follow = np.zeros(len(agent.Q))
            pi = eval_policy(agent, follow)
            er = expected_return(env, pi)
            pi_fix = pi.copy()
            pi_fix[P] = 0.0
            pi_fix[P, best_P] = 1.0
            er_fix = expected_return(env, pi_fix)
            pi_other = pi_opt.copy()
            pi_other[P] = pi[P]
            er_other = expected_return(env, pi_other)
            greedy_q = np.argmax(agent.Q, axis=1)
            pi_q = np.zeros_like(pi)
            pi_q[np.arange(len(pi)), greedy_q] = 1.0
            pi_q_fix = pi_q.copy()
            pi_q_fix[P] = 0.0
            pi_q_fix[P, best_P] = 1.0
            pi_q_via = pi_q_fix.copy()
            pi_q_via[via] = pi_opt[via]
            row_out = {
                "visit_P": visited, "advice_P": given,
                "reject_rate_P": rejected / given if given else np.nan,
                "p_reject_P": float(np.mean(p_rej)) if p_rej else np.nan,
                "t_h_wrong": agent.t_h(P, wrong) if agent.n_advised[P, wrong] else np.nan,
                "o_wrong": float(agent.o[P, wrong]), "b_wrong": float(agent.b[P, wrong]),
                "rmax_wrong_pos": float(agent.r_max.get((P, wrong), -np.inf) > 0),
                "t_q": agent.t_q, "p_wrong_eval": float(pi[P, wrong]),
                "exp_return": er, "exp_return_fixP": er_fix, "loss_P": er_fix - er,
                "above": float(er >= threshold), "above_fixP": float(er_fix >= threshold),
                "exp_return_Q": expected_return(env, pi_q),
                "q_best_P": float(int(np.argmax(agent.Q[P])) == best_P),
                "v_P": float(agent.v[P]),
                "exp_return_fixOther": er_other, "cost_P_alone": optimum - er_other,
                "exp_return_Q_fixP": expected_return(env, pi_q_fix),
                "q_opt_other": float(np.mean([greedy_q[o] in optimal[o] for o in others])),
                "q_opt_via_P": float(np.mean([greedy_q[o] in optimal[o] for o in via]))
                if via else np.nan,
                "q_opt_not_via_P": float(np.mean([greedy_q[o] in optimal[o] for o in not_via])),
                "exp_return_Q_fixViaP": expected_return(env, pi_q_via),
                "untried_via_P": float(np.mean([agent.Q[o, greedy_q[o]] == 0.0 for o in via]))
                if via else np.nan,
                "v_via_P": float(np.mean(agent.v[via])) if via else np.nan,
                "follow_other": float(follow[others].mean()),
                "o_other": float(np.mean(o_adv)) if (o_adv := [
                    float(agent.o[o, a]) for o in others
                    if (a := agent.advice_module_action(o)) is not None]) else np.nan,
                "rmax_min": min(agent.r_max.values()) if agent.r_max else np.nan,
                "rmax_max": max(agent.r_max.values()) if agent.r_max else np.nan,
                "reject_rate_other": rejected_other / given_other if given_other else np.nan,
            }
            for f, val in row_out.items():
                out[f][k, e] = val
    return out


def settled(curves: np.ndarray, threshold: float) -> np.ndarray:
    """Per experiment, the first episode (1-based) from which the curve stays >= threshold to
    the end of the budget; episodes + 1 if its last point is below."""
    below = curves < threshold
    n_ep = curves.shape[1]
    last_below = n_ep - 1 - np.argmax(below[:, ::-1], axis=1)  # index of the last miss
    return np.where(below.any(axis=1), last_below + 2, 1).astype(np.int64)


def rmax_split(out: dict[str, np.ndarray], per_exp: dict[str, np.ndarray],
               advice_episodes: int) -> dict[str, dict[str, float]]:
    """Experiments grouped by R_max(P, wrong) being a goal return after the advice episodes."""
    if advice_episodes == 0 or np.isnan(out["t_h_wrong"]).all():
        return {}  # policy-only: no advice, no R_max
    goal = out["rmax_wrong_pos"][:, advice_episodes - 1] > 0
    full_tq = np.flatnonzero(out["t_q"].mean(axis=0) >= 1.0)
    stop = int(full_tq[0]) if len(full_tq) else out["t_q"].shape[1]
    window = slice(advice_episodes, max(stop, advice_episodes + 1))
    groups: dict[str, dict[str, float]] = {}
    for name, mask in (("goal", goal), ("not goal", ~goal)):
        if not mask.any():
            continue
        g: dict[str, float] = {"n": int(mask.sum())}
        for f in (*CONV_CURVES[:3], "settled_fixOther"):
            g[f] = float(np.median(per_exp[f][mask]))
        g["p_wrong_eval"] = float(out["p_wrong_eval"][mask, window].mean())
        groups[name] = g
    return groups


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layout", default=None)
    ap.add_argument("--advice", default="consistent")
    ap.add_argument("--wrong-action", default="up")
    ap.add_argument("--variants", default="policy,t-sc,lunaa-cr,lunaa-bcr")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--experiments", type=int, default=100)
    ap.add_argument("--p-certain-incorrect", type=float, default=0.05,
                    help="false positives of the simulated cue (Fig. 4c)")
    ap.add_argument("--p-uncertain-correct", type=float, default=0.05,
                    help="false negatives of the simulated cue (Fig. 4c)")
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 5, 10, 20, 30, 40, 50, 60,
                                                                70, 80, 100])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    result: dict[str, Any] = {}
    layout_setting = Setting(advice=args.advice, layout=args.layout,
                             wrong_action=args.wrong_action)
    env, _ = build_world(layout_setting)
    threshold = convergence_threshold(optimal_expected_return(env.tables), 0.9)
    costs = cost_curve(layout_setting, threshold)
    result["layout"] = {"cost_curve": costs, "threshold": threshold}
    print(f"# layout {args.layout or 'default'}: start states whose optimal path passes P: "
          f"{states_via_P(env, build_world(layout_setting)[1])}; optimum "
          f"{optimal_expected_return(env.tables):.2f}, threshold {threshold:.2f}; expected "
          f"return of the optimal policy with '{args.wrong_action}' at P with probability p: "
          + ", ".join(f"{p:g}: {r:.2f}" for p, r in costs["returns"].items())
          + f"; largest p at the threshold {costs['p_tolerated']:.3f}")
    for seed in (int(x) for x in args.seeds.split(",")):
        setting = Setting(advice=args.advice, experiments=args.experiments, seed=seed,
                          layout=args.layout, wrong_action=args.wrong_action,
                          p_certain_incorrect=args.p_certain_incorrect,
                          p_uncertain_correct=args.p_uncertain_correct)
        conv_all: dict[str, dict[str, np.ndarray]] = {}
        for variant in args.variants.split(","):
            out = run_one(variant, setting, threshold)
            with warnings.catch_warnings():  # NaN columns: no advice at P in those episodes
                warnings.simplefilter("ignore", RuntimeWarning)
                means = {f: np.nanmean(v, axis=0) for f, v in out.items()}
            per_exp = {f: episodes_to_convergence(out[f], threshold, WINDOW) for f in CONV_CURVES}
            per_exp["settled_fixOther"] = settled(out["exp_return_fixOther"], threshold)
            conv_all[variant] = per_exp
            conv = {f: float(np.median(v)) for f, v in per_exp.items()}
            split = rmax_split(out, per_exp, setting.advice_episodes)
            entry: dict[str, Any] = {f: m.tolist() for f, m in means.items()}
            entry["median_convergence"] = conv
            entry["convergence"] = {f: v.tolist() for f, v in per_exp.items()}
            entry["split"] = split
            result.setdefault(f"seed{seed}", {})[variant] = entry
            print(f"\n# seed {seed} {variant} (threshold {threshold:.2f}); noise-free median "
                  "episodes to convergence: "
                  + ", ".join(f"{f} {conv[f]:g}" for f in conv) + "; after episode:")
            print("field               " + " ".join(f"{e:>6}" for e in args.episodes))
            for f in FIELDS:
                vals = " ".join(f"{means[f][e - 1]:6.2f}" for e in args.episodes)
                print(f"{f:<19} {vals}")
            for group, g in split.items():
                print(f"R_max(P, wrong) {group}: {g['n']} experiments, noise-free median "
                      + ", ".join(f"{f} {g[f]:g}" for f in (*CONV_CURVES[:3], "settled_fixOther"))
                      + f"; P(wrong at P) in evaluation {g['p_wrong_eval']:.2f}")
        if len(conv_all) > 1:
            curves = (*CONV_CURVES, "settled_fixOther")
            tests = {f: group_statistics({v: c[f] for v, c in conv_all.items()})["posthoc_conover"]
                     for f in curves}
            result[f"seed{seed}"]["conover"] = tests
            names = list(conv_all)
            print(f"\n# seed {seed}: Conover p between the variants' noise-free episodes to "
                  "convergence")
            for f in curves:
                pairs = ", ".join(f"{a}-{b} {tests[f][a][b]:.3g}"
                                  for i, a in enumerate(names) for b in names[i + 1:])
                print(f"{f:<19} {pairs}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result))


if __name__ == "__main__":
    main()
