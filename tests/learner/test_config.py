"""Per-task self-confidence defaults of services/learner/config.py."""

from __future__ import annotations

import pytest

from services.learner.config import (
    TUNED_SELF_CONFIDENCE,
    TUNED_SELF_CONFIDENCE_SORTING,
    tuned_self_confidence,
    variant_config,
)


def test_each_task_has_its_own_defaults_and_explicit_values_win() -> None:
    grid = variant_config("lunaa-cr")
    assert (grid.e_start, grid.slope) == TUNED_SELF_CONFIDENCE["lunaa-cr"]
    for v in ("t-sc", "lunaa-cr"):
        sorting = variant_config(v, task="sorting")
        assert (sorting.e_start, sorting.slope) == tuned_self_confidence("sorting")[v]
    for v, pair in TUNED_SELF_CONFIDENCE_SORTING.items():
        assert tuned_self_confidence("sorting")[v] == pair
    # a variant the sorting task was not tuned for falls back to the gridworld's values
    assert tuned_self_confidence("sorting")["lunaa-c"] == TUNED_SELF_CONFIDENCE["lunaa-c"]
    cfg = variant_config("t-sc", task="sorting", e_start=3.0, slope=0.5)
    assert (cfg.e_start, cfg.slope) == (3.0, 0.5)
    with pytest.raises(ValueError, match="unknown task"):
        variant_config("t-sc", task="kitchen")
