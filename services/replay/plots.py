"""Replay figures (matplotlib, Agg): learning curves with mean +- std, per-session scores."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_curves(curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                advice_episodes: int, path: Path, title: str) -> Path:
    """Mean evaluation return per episode with a +-1 std band, one line per variant (Fig. 5e)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, (mean, std) in curves.items():
        x = range(1, len(mean) + 1)
        lo = [m - s for m, s in zip(mean, std, strict=True)]
        hi = [m + s for m, s in zip(mean, std, strict=True)]
        (line,) = ax.plot(x, mean, label=name, linewidth=1.8)
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.18, linewidth=0)
    if advice_episodes > 0:
        ax.axvline(advice_episodes + 0.5, color="grey", linestyle=":", linewidth=1)
        ax.text(advice_episodes + 0.6, ax.get_ylim()[0], " end of advice", color="grey",
                va="bottom", fontsize=8)
    ax.set_xlabel("episode")
    ax.set_ylabel("average evaluation return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_sessions(scores: Mapping[str, Mapping[str, float]], path: Path, title: str,
                  ylabel: str = "mean evaluation return per session") -> Path:
    """Per-session scores per variant: boxplots, each session's values joined by a grey line."""
    names = list(scores)
    sessions = sorted(set().union(*[set(s) for s in scores.values()])) if names else []
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(names), 4.0), dpi=120)
    data = [[scores[n][s] for s in sessions if s in scores[n]] for n in names]
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(names) + 1), names)
    for s in sessions:
        xs = [i + 1 for i, n in enumerate(names) if s in scores[n]]
        ys = [scores[n][s] for n in names if s in scores[n]]
        ax.plot(xs, ys, color="grey", alpha=0.35, linewidth=0.8, marker=".", markersize=3)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
