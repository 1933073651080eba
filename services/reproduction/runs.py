"""Gridworld comparisons of Sec. IV-A: run variants, episodes to convergence, statistics."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from services.learner.config import LunaaConfig, variant_config
from services.learner.engine import run_experiments
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import Action, GridWorldEnv, Layout, Tables
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

ENGINE = "engine"

#: Primary criterion: the evaluation return of episode e and the WINDOW - 1 following ones
#: each reach THRESHOLD_FRACTION of the optimal expected return from a random start.
WINDOW = 5
THRESHOLD_FRACTION = 0.9
#: Secondary, strict criterion: STRICT_WINDOW consecutive evaluation points each reaching
#: STRICT_FRACTION of the optimal expected return (a single failed run out of 50 breaks it).
STRICT_WINDOW = 10
STRICT_FRACTION = 0.99


@dataclass(frozen=True)
class Setting:
    """Everything of one comparison except the variant: teacher, budget, seed, layout."""

    advice: str = "inconsistent"
    experiments: int = 100
    eval_runs: int = 50
    episodes: int = 100
    advice_episodes: int = 20
    seed: int = 0
    layout: str | None = None
    wrong_action: str = "up"
    p_uncertain_correct: float = 0.05
    p_certain_incorrect: float = 0.05
    reject_advice: bool = True
    """Algorithm 1 line 11: given advice is rejected with p_reject of Eq. (14) (the paper's
    algorithm; only its human Ex.1 follows all advice). False: ``--no-reject-advice``."""
    eval_explore: bool = False

    def spec(self) -> RunSpec:
        return RunSpec(self.episodes, self.advice_episodes, self.eval_runs, self.eval_explore)


@dataclass(frozen=True)
class Job:
    """One variant in one setting: the unit of work (100 experiments) handed to a worker."""

    variant: str
    setting: Setting
    e_start: float | None = None
    slope: float | None = None

    def config(self) -> LunaaConfig:
        return variant_config(self.variant, e_start=self.e_start, slope=self.slope,
                              reject_advice=self.setting.reject_advice)

    def canonical(self) -> Job:
        """The same work with the inputs the variant ignores normalised, so it is run once.

        Policy-only never looks at advice; the advice module has no self-confidence and no
        behavioural indicator; only consistent advice uses the wrong action.
        """
        cfg = self.config()
        s = self.setting
        if not cfg.uses_b:
            s = replace(s, p_uncertain_correct=0.05, p_certain_incorrect=0.05)
        if s.advice != AdviceKind.CONSISTENT:
            s = replace(s, wrong_action="up")
        if not cfg.uses_advice:
            s = replace(s, advice="correct", wrong_action="up", reject_advice=False)
        job = replace(self, variant=cfg.variant, setting=s, e_start=cfg.e_start, slope=cfg.slope)
        if not cfg.uses_advice or not cfg.self_confidence:
            job = replace(job, e_start=None, slope=None)
        return job


def parse_action(name: str) -> int:
    try:
        return int(Action[name.upper()])
    except KeyError:
        raise ValueError(f"unknown action {name!r}; use up, down, left or right") from None


def build_world(setting: Setting) -> tuple[GridWorldEnv, SimulatedTeacher]:
    """Environment and simulated teacher of a setting; raises ValueError on bad input."""
    env = GridWorldEnv(Layout.load(setting.layout))
    teacher = SimulatedTeacher.for_tables(
        env.tables, env.layout.unreliable_state, AdviceKind(setting.advice),
        wrong_action=parse_action(setting.wrong_action),
        p_uncertain_correct=setting.p_uncertain_correct,
        p_certain_incorrect=setting.p_certain_incorrect)
    return env, teacher


def validate(setting: Setting, variants: Iterable[str]) -> None:
    """Raise ValueError (one line) for anything the workers would choke on."""
    for name, value, low in (("experiments", setting.experiments, 2),
                             ("eval-runs", setting.eval_runs, 1),
                             ("episodes", setting.episodes, 1),
                             ("advice-episodes", setting.advice_episodes, 0)):
        if value < low:
            raise ValueError(f"--{name} must be at least {low}, got {value}")
    if setting.advice not in {k.value for k in AdviceKind}:
        raise ValueError(f"unknown advice {setting.advice!r}; use correct, inconsistent or "
                         "consistent")
    build_world(setting)
    for v in variants:
        variant_config(v)


def run_job(job: Job) -> np.ndarray:
    """Evaluation curves (experiments, episodes) of one job: the single run-engine call site."""
    env, teacher = build_world(job.setting)
    s = job.setting
    return run_experiments(job.config(), env, teacher, s.spec(), s.seed, s.experiments)


def run_jobs(jobs: Sequence[Job], workers: int | None = None,
             progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
             ) -> dict[Job, np.ndarray]:
    """Run every distinct job once (over ``workers`` processes); keyed by the jobs as given."""
    unique = list(dict.fromkeys(j.canonical() for j in jobs))
    workers = min(workers or os.cpu_count() or 1, len(unique))
    done: dict[Job, np.ndarray] = {}
    if workers <= 1:
        results: Iterable[Any] = ((j, run_job(j)) for j in unique)
        for job, curves in progress(results, len(unique)) if progress else results:
            done[job] = curves
    else:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        with multiprocessing.get_context(method).Pool(workers) as pool:
            it = pool.imap_unordered(_job_with_key, unique)
            for job, curves in progress(it, len(unique)) if progress else it:
                done[job] = curves
    return {j: done[j.canonical()] for j in jobs}


def _job_with_key(job: Job) -> tuple[Job, np.ndarray]:
    return job, run_job(job)


# --- convergence ---------------------------------------------------------------------------
def optimal_expected_return(tables: Tables) -> float:
    """Mean over the start states of the best undiscounted episode return (finite-horizon DP).

    Exact for the environment: -1 per step, +100 goal / -100 fire end the episode, the step
    that reaches the step limit gets 0 (the paper's r=0 on truncation).
    """
    nxt, rew, term = tables.next_state, tables.reward, tables.terminal
    v = np.max(np.where(term, rew, 0.0), axis=1)  # one step left: truncation pays 0
    for _ in range(tables.max_steps - 1):
        v = np.max(np.where(term, rew, rew + v[nxt]), axis=1)
    return float(v[tables.start_states].mean())


def convergence_threshold(optimum: float, fraction: float) -> float:
    """``fraction`` of the optimum, read as "within (1 - fraction) of it" if it is negative."""
    return optimum - (1.0 - fraction) * abs(optimum)


def episodes_to_convergence(curves: np.ndarray, threshold: float, window: int) -> np.ndarray:
    """First episode e (1-based) whose return and the ``window - 1`` next are >= threshold.

    Experiments that never converge (including those too short for a full window) get
    ``episodes + 1``: right-censored at the end of the budget.
    """
    n_exp, n_ep = curves.shape
    out = np.full(n_exp, n_ep + 1, dtype=np.int64)
    if n_ep < window:
        return out
    ok = np.lib.stride_tricks.sliding_window_view(curves >= threshold, window, axis=1).all(2)
    hit = ok.any(axis=1)
    out[hit] = ok[hit].argmax(axis=1) + 1
    return out


@dataclass(frozen=True)
class Criterion:
    name: str
    fraction: float
    window: int

    def describe(self, optimum: float) -> dict[str, Any]:
        return {
            "name": self.name,
            "definition": (f"first episode e (1-based) such that the mean evaluation return of "
                           f"episodes e..e+{self.window - 1} is each >= {self.fraction:g} x "
                           f"the optimal expected return from a random start; never-converged "
                           f"experiments count as episodes+1 (censored)"),
            "window": self.window,
            "fraction": self.fraction,
            "optimal_expected_return": optimum,
            "threshold": convergence_threshold(optimum, self.fraction),
        }


PRIMARY = Criterion("primary", THRESHOLD_FRACTION, WINDOW)
STRICT = Criterion("strict", STRICT_FRACTION, STRICT_WINDOW)


# --- statistics ----------------------------------------------------------------------------
def group_statistics(groups: dict[str, np.ndarray]) -> dict[str, Any]:
    """Kruskal-Wallis over the groups and Conover's post-hoc p-values (no p adjustment)."""
    names = list(groups)
    samples = [np.asarray(groups[n], dtype=float) for n in names]
    if len(samples) < 2:
        return {"kruskal": None, "posthoc_conover": {}}
    pooled = np.concatenate(samples)
    if np.all(pooled == pooled[0]):  # kruskal refuses identical values: no difference at all
        return {"kruskal": {"statistic": 0.0, "p": 1.0, "note": "all values identical"},
                "posthoc_conover": {a: {b: 1.0 for b in names} for a in names}}
    # scipy / scikit-posthocs take ~2 s to import: only when statistics are asked for, so that
    # every other `lunaa` command (services included) starts fast.
    import scikit_posthocs
    from scipy import stats

    h, p = stats.kruskal(*samples)
    table = scikit_posthocs.posthoc_conover(samples).to_numpy()
    conover = {a: {b: _finite(table[i, j]) for j, b in enumerate(names)}
               for i, a in enumerate(names)}
    return {"kruskal": {"statistic": float(h), "p": float(p)}, "posthoc_conover": conover}


def _finite(x: float) -> float:
    return 1.0 if not np.isfinite(x) else float(x)


def summarise(curves: np.ndarray, optimum: float, criterion: Criterion) -> dict[str, Any]:
    """Episodes to convergence per experiment and its summary for one criterion."""
    etc = episodes_to_convergence(curves, convergence_threshold(optimum, criterion.fraction),
                                  criterion.window)
    censored = int(np.sum(etc > curves.shape[1]))
    return {"episodes_to_convergence": etc.tolist(), "median": float(np.median(etc)),
            "mean": float(np.mean(etc)), "censored": censored}


def compare(labelled: dict[str, tuple[Job, np.ndarray]], optimum: float) -> dict[str, Any]:
    """The JSON-ready comparison of labelled variants (curves, convergence, statistics)."""
    variants: dict[str, Any] = {}
    for label, (job, curves) in labelled.items():
        cfg = job.config()
        primary = summarise(curves, optimum, PRIMARY)
        strict = summarise(curves, optimum, STRICT)
        variants[label] = {
            "variant": cfg.variant,
            "e_start": cfg.e_start if cfg.uses_advice and cfg.self_confidence else None,
            "slope": cfg.slope if cfg.uses_advice and cfg.self_confidence else None,
            "setting": asdict(job.setting),
            **primary,
            "strict": strict,
            "auc_mean": float(curves.mean()),
            "final_return_mean": float(curves[:, -1].mean()),
            "curve_mean": curves.mean(axis=0).tolist(),
            "curve_std": curves.std(axis=0).tolist(),
        }
    out: dict[str, Any] = {
        "variants": variants,
        "convergence": {"primary": PRIMARY.describe(optimum), "strict": STRICT.describe(optimum)},
        **group_statistics({k: np.array(v["episodes_to_convergence"])
                            for k, v in variants.items()}),
        "strict_statistics": group_statistics({k: np.array(v["strict"]["episodes_to_convergence"])
                                               for k, v in variants.items()}),
    }
    return out


def optimum_of(setting: Setting) -> float:
    env, _ = build_world(setting)
    return optimal_expected_return(env.tables)


def run_comparison(setting: Setting, variants: Sequence[str], e_start: float | None = None,
                   slope: float | None = None, workers: int | None = None,
                   progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                   ) -> dict[str, Any]:
    """``lunaa gridworld run``: the named variants in one setting, same seed for each."""
    validate(setting, variants)
    jobs = {v: Job(v, setting, e_start, slope) for v in variants}
    curves = run_jobs(list(jobs.values()), workers, progress)
    result = compare({v: (j, curves[j]) for v, j in jobs.items()}, optimum_of(setting))
    result["config"] = {**asdict(setting), "engine": ENGINE, "variants": list(variants),
                        "e_start": e_start, "slope": slope,
                        "posthoc_p_adjust": None, "seeds": "every variant uses the same root "
                        "seed; experiment k draws from SeedSequence(seed).spawn(experiments)[k]"}
    return result
