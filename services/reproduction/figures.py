"""Fig. 3b-d and 4a-c of the paper: which runs each panel needs, plots and the report."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.learner.config import variant_config  # noqa: E402
from services.reproduction.runs import (  # noqa: E402
    ENGINE,
    Job,
    Setting,
    compare,
    group_statistics,
    optimum_of,
    run_jobs,
    validate,
)
from services.reproduction.tuning import first_tq_episode  # noqa: E402

P_FALSE = (0.05, 0.1, 0.2, 0.3, 0.5)
"""P(uncertain | correct) and P(certain | incorrect) tested in Fig. 4c."""
E_FACTORS = (0.25, 0.5, 2.0)
SLOPE_FACTORS = (0.5, 2.0, 4.0)


@dataclass(frozen=True)
class Panel:
    """One subplot: labelled jobs drawn as mean +- std bands and compared statistically."""

    figure: str
    title: str
    jobs: dict[str, Job]


MIN_ACTING = 0.25
"""Share of the budget in which a variation's t_q must be > 0: variations centre on e_start at
most (1 - MIN_ACTING) x episodes, so self-confidence acts in every one of them."""


def variation_centre(e_start: float, episodes: int) -> float:
    """The e_start the variations are taken around: the tuned one, or the latest start that
    still leaves t_q acting in MIN_ACTING of the budget when the tuned one starts later (an
    optimum on the plateau where t_q never acts: variations there would be identical runs)."""
    return min(e_start, float(int((1.0 - MIN_ACTING) * episodes)))


def variations(variant: str, setting: Setting,
               tuned: tuple[float, float] | None = None) -> dict[str, Job]:
    """The tuned (e_start, slope) of a variant and one-at-a-time variations around it:
    e_start x 1/4, 1/2, 2 and slope x 1/2, 2, 4 (the same relative steps for every method),
    taken around :func:`variation_centre` and with e_start capped there, so t_q > 0 within the
    budget in every variation (the first such episode is in the report)."""
    cfg = variant_config(variant)
    e0, m0 = cfg.e_start, cfg.slope
    c = variation_centre(e0, setting.episodes)
    cap = float(int((1.0 - MIN_ACTING) * setting.episodes))
    pairs = [(e0, m0), (c, m0)] + [(min(cap, c * f), m0) for f in E_FACTORS] + [
        (c, min(1.0, m0 * f)) for f in SLOPE_FACTORS]
    out = {}
    for e, m in dict.fromkeys(pairs):
        tag = " (tuned)" if (e, m) == (e0, m0) else ""
        out[f"{variant} e_start={e:g} m={m:g}{tag}"] = Job(variant, setting, e, m)
    return out


def plan(base: Setting) -> list[Panel]:
    """Every panel of Fig. 3b-d and 4a-c for the given budget and seed."""
    correct = replace(base, advice="correct")
    inconsistent = replace(base, advice="inconsistent")
    consistent = replace(base, advice="consistent")

    def named(setting: Setting, *variants: str) -> dict[str, Job]:
        return {v: Job(v, setting) for v in variants}

    policy = named(base, "policy")
    fn = {f"lunaa-bcr P(uncertain|correct)={p:g}":
          Job("lunaa-bcr", replace(consistent, p_uncertain_correct=p)) for p in P_FALSE}
    fp = {f"lunaa-bcr P(certain|incorrect)={p:g}":
          Job("lunaa-bcr", replace(consistent, p_certain_incorrect=p)) for p in P_FALSE}
    return [
        Panel("fig3b", "advice module: correct vs inconsistent wrong advice at P",
              {"advice-module correct": Job("advice-module", correct),
               "advice-module inconsistent": Job("advice-module", inconsistent), **policy}),
        Panel("fig3c", "inconsistent wrong advice at P",
              named(inconsistent, "policy", "t-sc", "lunaa-cr")),
        Panel("fig3d", "consistent wrong advice at P",
              named(consistent, "policy", "t-sc", "lunaa-cr", "lunaa-bcr")),
        Panel("fig4a", "T-SC, self-confidence variations (consistent advice)",
              {**variations("t-sc", consistent), **policy}),
        Panel("fig4b", "LUNAA-BCR, self-confidence variations (consistent advice)",
              {**variations("lunaa-bcr", consistent), **policy}),
        Panel("fig4c", "LUNAA-BCR, false negatives (consistent advice)", {**fn, **policy}),
        Panel("fig4c", "LUNAA-BCR, false positives (consistent advice)", {**fp, **policy}),
    ]


def legend_label(label: str, v: dict[str, Any]) -> str:
    """``t-sc (median 58 episodes)``; ``policy (did not converge)`` when no experiment met the
    criterion within the budget (its median is the censored episodes + 1, not a result);
    ``... (median > 100 episodes: 3 of 5 did not converge)`` when most did not."""
    episodes = len(v["curve_mean"])
    n, censored = len(v["episodes_to_convergence"]), int(v["censored"])
    if n and censored == n:
        return f"{label} (did not converge)"
    if v["median"] > episodes:
        return (f"{label} (median > {episodes} episodes: {censored} of {n} did not "
                f"converge)")
    return f"{label} (median {v['median']:g} episodes)"


def plot(panels: list[Panel], results: list[dict[str, Any]], path: Path) -> None:
    """One PNG: a subplot per panel, mean +- std over experiments of the evaluation return."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2), squeeze=False)
    for ax, panel, res in zip(axes[0], panels, results, strict=True):
        for label, v in res["variants"].items():
            mean, std = v["curve_mean"], v["curve_std"]
            x = range(1, len(mean) + 1)
            (line,) = ax.plot(x, mean, label=legend_label(label, v), lw=1.4)
            lo = [m - s for m, s in zip(mean, std, strict=True)]
            hi = [m + s for m, s in zip(mean, std, strict=True)]
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        thr = res["convergence"]["primary"]["threshold"]
        ax.axhline(thr, color="grey", ls=":", lw=1, label=f"convergence threshold {thr:.1f}")
        ax.set(title=panel.title, xlabel="episode", ylabel="average evaluation return",
               ylim=(-110, 105))
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_figures(base: Setting, out: Path, workers: int | None = None,
                progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                ) -> dict[str, Any]:
    """Run every panel's jobs (each distinct one once), write the PNGs, report.md and JSON."""
    panels = plan(base)
    validate(base, [])
    for p in panels:
        for job in p.jobs.values():
            validate(job.setting, [job.variant])
    all_jobs = [j for p in panels for j in p.jobs.values()]
    curves = run_jobs(all_jobs, workers, progress)
    optimum = optimum_of(base)
    results = [compare({k: (j, curves[j]) for k, j in p.jobs.items()}, optimum) for p in panels]
    for p, res in zip(panels, results, strict=True):
        if p.figure.startswith("fig4"):  # sensitivity: do the variations differ among themselves?
            res["without_policy"] = group_statistics(
                {k: np.array(v["episodes_to_convergence"])
                 for k, v in res["variants"].items() if k != "policy"})
    out.mkdir(parents=True, exist_ok=True)
    by_figure: dict[str, list[int]] = {}
    for i, p in enumerate(panels):
        by_figure.setdefault(p.figure, []).append(i)
    for fig, idx in by_figure.items():
        plot([panels[i] for i in idx], [results[i] for i in idx], out / f"{fig}.png")
    doc = {
        "config": {**asdict(base), "engine": ENGINE, "posthoc_p_adjust": None,
                   "distinct_runs": len({j.canonical() for j in all_jobs})},
        "panels": [{"figure": p.figure, "title": p.title, **r}
                   for p, r in zip(panels, results, strict=True)],
    }
    (out / "gridworld.json").write_text(json.dumps(doc, indent=1))
    (out / "report.md").write_text(report(doc))
    return doc


def _fmt_p(p: float | None) -> str:
    if p is None:
        return "-"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def report(doc: dict[str, Any]) -> str:
    """Markdown with, per panel, medians, censoring, Kruskal-Wallis and pairwise Conover."""
    cfg = doc["config"]
    first = doc["panels"][0]["convergence"]
    lines = [
        "# Gridworld reproduction (Sec. IV-A)", "",
        f"{cfg['experiments']} experiments x {cfg['episodes']} episodes, {cfg['eval_runs']} "
        f"evaluation runs after each episode, seed {cfg['seed']}, run by services.learner."
        f"{cfg['engine']}, "
        f"evaluation Q part {'epsilon-greedy' if cfg['eval_explore'] else 'greedy'}.", "",
        f"Primary criterion: {first['primary']['definition']} "
        f"(threshold {first['primary']['threshold']:.2f} of optimum "
        f"{first['primary']['optimal_expected_return']:.2f}).",
        f"Strict criterion: {first['strict']['definition']} "
        f"(threshold {first['strict']['threshold']:.2f}).", "",
        "Conover p-values are unadjusted (as the paper reports them).", "",
    ]
    for panel in doc["panels"]:
        lines += [f"## {panel['figure']}: {panel['title']}", "",
                  "| variant | e_start | slope | first episode t_q > 0 | median | mean | censored "
                  "| strict median | strict censored | mean return | final return |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for label, v in panel["variants"].items():
            es = "-" if v["e_start"] is None else f"{v['e_start']:g}"
            sl = "-" if v["slope"] is None else f"{v['slope']:g}"
            tq = "-" if v["e_start"] is None else str(
                first_tq_episode(v["e_start"], v["slope"], cfg["episodes"]) or "never")
            lines.append(
                f"| {label} | {es} | {sl} | {tq} | {v['median']:g} | {v['mean']:.1f} | "
                f"{v['censored']} | {v['strict']['median']:g} | {v['strict']['censored']} | "
                f"{v['auc_mean']:.1f} | {v['final_return_mean']:.1f} |")
        if "without_policy" in panel and panel["without_policy"]["kruskal"]:
            kw = panel["without_policy"]["kruskal"]
            lines += ["", f"sensitivity (primary, variations only, policy left out): "
                          f"Kruskal-Wallis chi2 = {kw['statistic']:.1f}, p = {_fmt_p(kw['p'])}"]
        for key, name in (("", "primary"), ("strict_statistics", "strict")):
            st = panel if not key else panel[key]
            kw = st["kruskal"]
            if kw is None:
                continue
            lines += ["", f"{name}: Kruskal-Wallis chi2 = {kw['statistic']:.1f}, "
                          f"p = {_fmt_p(kw['p'])}; Conover:"]
            labels = list(st["posthoc_conover"])
            for i, a in enumerate(labels):
                for b in labels[i + 1:]:
                    lines.append(f"- {a} vs {b}: p = {_fmt_p(st['posthoc_conover'][a][b])}")
        lines.append("")
    return "\n".join(lines)
