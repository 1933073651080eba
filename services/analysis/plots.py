"""Boxplots of the behavioural-cue analysis in the layout of the paper's Fig. 6 (matplotlib Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from services.analysis.cues import AdviceRecord  # noqa: E402

COLOURS = {"non_sorting": "#f28e2b", "sorting": "#9467bd", "sorting_known": "#59a14f",
           "sorting_unknown": "#e15759"}
LABELS = {"non_sorting": "non-sorting", "sorting": "sorting", "sorting_known": "sorting known",
          "sorting_unknown": "sorting unknown"}
YLABEL = {"incorrect": "share of incorrect advice", "rt_ms": "response time RT [s]",
          "rt": "rt indicator (Eq. 4)", "fb": "facial dynamics FB", "f": "f indicator (Eq. 5)",
          "b_lop": "b score, LOP (Eq. 6)", "b_iop": "b score, IOP (Eq. 7)"}
#: Panel -> (file stem, metric, groups, whether values are per participant).
PANELS = {
    "a": ("fig6a_incorrect", "incorrect", ("non_sorting", "sorting"), True),
    "d": ("fig6d_rt", "rt_ms", ("non_sorting", "sorting"), False),
    "g": ("fig6g_fb", "fb", ("non_sorting", "sorting"), False),
    "e": ("fig6e_rt", "rt_ms", ("non_sorting", "sorting_known", "sorting_unknown"), False),
    "f": ("fig6f_rt_indicator", "rt", ("non_sorting", "sorting_known", "sorting_unknown"), False),
    "h": ("fig6h_fb", "fb", ("non_sorting", "sorting_known", "sorting_unknown"), False),
    "i": ("fig6i_f", "f", ("non_sorting", "sorting_known", "sorting_unknown"), False),
    "b": ("fig6b_b_lop", "b_lop", ("non_sorting", "sorting_known", "sorting_unknown"), False),
    "c": ("fig6c_b_iop", "b_iop", ("non_sorting", "sorting_known", "sorting_unknown"), False),
}


def _values(records: Sequence[AdviceRecord], metric: str, group: str,
            per_participant: dict[str, dict[str, dict[str, float]]] | None) -> list[float]:
    if per_participant is not None:
        return [g[group][metric] for g in per_participant.values()
                if metric in g.get(group, {})]
    scale = 1000.0 if metric == "rt_ms" else 1.0
    return [v / scale for r in records if group in r.groups
            if (v := r.value(metric)) is not None]


def panel(path: Path, title: str, metric: str, groups: Sequence[str],
          by_protocol: dict[str, tuple[Sequence[AdviceRecord], Any]]) -> Path | None:
    """One boxplot figure: for each protocol, one box per group (median orange, mean dotted)."""
    data, labels, colours = [], [], []
    for name, (records, pp) in by_protocol.items():
        for g in groups:
            vals = _values(records, metric, g, pp)
            if vals:
                data.append(vals)
                labels.append(f"{name}\n{LABELS[g]}")
                colours.append(COLOURS[g])
    if not data:
        return None
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(data) + 1.5), 4.2))
    box = ax.boxplot(data, patch_artist=True, showmeans=True, meanline=True,
                     medianprops={"color": "#ff7f0e", "linewidth": 2},
                     meanprops={"color": "green", "linestyle": ":", "linewidth": 1.5})
    for patch, c in zip(box["boxes"], colours, strict=True):
        patch.set_facecolor(c)
        patch.set_alpha(0.55)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
    ax.set_ylabel(YLABEL[metric])
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig6(out: Path, results: dict[str, tuple[list[AdviceRecord], dict[str, Any]]]) -> list[Path]:
    """Every panel that has data; ``results``: protocol -> (records, per-participant medians)."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for key, (stem, metric, groups, per_p) in PANELS.items():
        three = len(groups) == 3
        chosen = {name: (recs, pp if per_p else None) for name, (recs, pp) in results.items()
                  if not three or any(r.known is not None for r in recs)}
        what = "per-participant share" if per_p else "per advice"
        p = panel(out / f"{stem}.png", f"Fig. 6({key}): {YLABEL[metric]} ({what})", metric,
                  groups, chosen)
        if p is not None:
            written.append(p)
    return written
