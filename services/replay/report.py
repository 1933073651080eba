"""Replay outputs: the JSON summary, report.md and the PNG figures of one batch."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from services.replay import plots, stats
from services.replay.jobs import BatchResult


def summarise(result: BatchResult) -> dict[str, Any]:
    """Everything the report shows, as JSON-ready data: ``variants.<name>.per_session``, the
    learning curves, the per-participant summary and ``tests`` (statistic, p per pair)."""
    scores = {v: stats.session_scores(c) for v, c in result.curves.items()}
    variants: dict[str, Any] = {}
    for v, curves in result.curves.items():
        mean, std = stats.learning_curve(curves) if curves else ([], [])
        vals = list(scores[v].values())
        variants[v] = {
            "per_session": scores[v],
            "per_session_std": {s: float(c.mean(axis=1).std()) for s, c in curves.items()},
            "curve_mean": mean, "curve_std": std,
            "median": float(np.median(vals)) if vals else None,
            "mean": float(np.mean(vals)) if vals else None,
            "final_mean": mean[-1] if mean else None,
        }
    participants = []
    for rec, protocol in result.loaded.records:
        rts = [a.response_time_ms for a in rec.advice]
        participants.append({
            "session": rec.session_id, "participant": rec.participant, "protocol": protocol.name,
            "advice": len(rec.advice), "share_incorrect": rec.share_incorrect,
            "median_rt_ms": float(np.median(rts)) if rts else None,
            "b_sources": sorted({a.b_source for a in rec.advice}),
            "scores": {v: scores[v].get(rec.session_id) for v in result.curves},
            "notes": list(rec.notes)})
    args = asdict(result.args)
    return {
        "args": args, "episodes": result.episodes, "advice_episodes": result.advice_episodes,
        "sessions": [r.session_id for r, _ in result.loaded.records],
        "skipped": result.loaded.skipped, "computed": result.computed, "reused": result.reused,
        "score": "mean evaluation return over episodes and seeds, per session",
        "variants": variants, "participants": participants,
        "tests": stats.compare(scores),
    }


def _clean(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def write_outputs(result: BatchResult, out_dir: Path, json_path: Path | None = None,
                  command: str = "") -> dict[str, Any]:
    """report.md, curves.png, sessions.png and summary.json in ``out_dir`` (and ``json_path``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = _clean(summarise(result))
    title = ", ".join(sorted(result.advice_episodes)) or "no sessions"
    adv = max(result.advice_episodes.values(), default=0)
    curves = {v: (d["curve_mean"], d["curve_std"]) for v, d in summary["variants"].items()
              if d["curve_mean"]}
    figures = []
    if curves:
        heading = f"Replay of {len(summary['sessions'])} sessions ({title})"
        figures.append(plots.plot_curves(curves, adv, out_dir / "curves.png", heading))
        figures.append(plots.plot_sessions({v: d["per_session"] for v, d in
                                            summary["variants"].items()},
                                           out_dir / "sessions.png", "Per-session scores"))
    summary["figures"] = [p.name for p in figures]
    text = json.dumps(summary, indent=2, sort_keys=False)
    (out_dir / "summary.json").write_text(text + "\n", encoding="utf-8")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(text + "\n", encoding="utf-8")
    (out_dir / "report.md").write_text(report_md(summary, command), encoding="utf-8")
    return summary


def _f(x: float | None, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def report_md(summary: dict[str, Any], command: str = "") -> str:
    a = summary["args"]
    lines = ["# Replay of recorded sessions", ""]
    if command:
        lines += ["```", command, "```", ""]
    lines += [
        f"{len(summary['sessions'])} sessions replayed, {len(summary['skipped'])} skipped; "
        f"{a['seeds']} seeds x {a['eval_runs']} evaluation runs after each of "
        f"{summary['episodes']} episodes; recorded advice in the first "
        + ", ".join(f"{n} ({p})" for p, n in sorted(summary["advice_episodes"].items()))
        + " episodes, then learning on the shared-control policy (Sec. IV-B.1, Fig. 5e). "
        "Recorded advice is matched to the replayed agent's states as docs/REPLAY.md describes.",
        "", f"Score: {summary['score']} (higher learns faster).", "",
        "## Variants", "", "| variant | median score | mean score | final mean return |",
        "|---|---|---|---|"]
    for v, d in summary["variants"].items():
        lines.append(f"| {v} | {_f(d['median'])} | {_f(d['mean'])} | {_f(d['final_mean'])} |")
    lines += ["", "## Tests", "", "| test | a | b | n | statistic | z | p | median a | median b |",
              "|---|---|---|---|---|---|---|---|---|"]
    for t in summary["tests"]:
        n = t.get("n", f"{t.get('n_a')}/{t.get('n_b')}")
        lines.append(f"| {t['test']} | {t['a']} | {t['b']} | {n} | {_f(t['statistic'])} | "
                     f"{_f(t.get('z'))} | {stats.fmt_p(t['p'])} | {_f(t['median_a'])} | "
                     f"{_f(t['median_b'])} |")
    if not summary["tests"]:
        lines.append("| (fewer than two variants with sessions) | | | | | | | | |")
    lines += ["", "Wilcoxon signed-rank: paired by session, two-sided. Mann-Whitney U: against "
              "policy-only, two-sided.", ""]
    for fig in summary.get("figures", []):
        lines += [f"![{fig}]({fig})", ""]
    names = list(summary["variants"])
    lines += ["## Participants", "",
              "| session | participant | protocol | advice | incorrect | median RT (ms) | "
              + " | ".join(names) + " |", "|---|---|---|---|---|---|" + "---|" * len(names)]
    for p in summary["participants"]:
        lines.append(f"| {p['session']} | {p['participant']} | {p['protocol']} | {p['advice']} | "
                     f"{p['share_incorrect']:.0%} | {_f(p['median_rt_ms'], 0)} | "
                     + " | ".join(_f(p["scores"].get(v)) for v in names) + " |")
    if summary["skipped"]:
        lines += ["", "## Skipped sessions", ""]
        lines += [f"- `{s['session']}`: {s['reason']}" for s in summary["skipped"]]
    return "\n".join(lines) + "\n"
