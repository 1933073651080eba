"""The assignment rule of a study: which condition (and block-list slot) the next visit gets.

Pure: no database, no clock of its own. storage.repo.enrol_visit reads the study's visits
inside the transaction that serialises enrolments, gives them to :func:`assign` with the time,
and writes the visit and the audit row (the counts the rule saw, its reason) with the result.

What counts: completed visits, plus visits under way (enrolled or in progress) that were
enrolled less than ``cutoff_minutes`` ago. Refused, abandoned and withdrawn visits free their
slot (they count for nothing), and so does a visit under way past the cutoff (a visit left
open by mistake does not block its condition forever; it counts again once it completes).

Rules:

- ``balanced`` (balanced by completion): among the conditions below their cap, the one with
  the fewest counted visits; ties go to the fewer completed, then to the file's order. With
  one booth (one visit at a time) the completed visits per condition never differ by more
  than one (tests/studies/test_assignment.py drives it through random dropouts).
- ``block_list``: a list of permuted blocks drawn from the study's seed (each block holds
  every condition ``block_size / len(conditions)`` times, in random order); the next visit
  takes the lowest position no counted visit holds, so a freed slot is given again first.
"""

from __future__ import annotations

import random
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from storage.models import VISIT_ACTIVE

#: Visit statuses that hold a slot while they last (and are younger than the cutoff).
UNDER_WAY = VISIT_ACTIVE


class StudyFull(ValueError):
    """Every condition is at its cap (or the block list is used up)."""


@dataclass(frozen=True)
class ConditionSpec:
    name: str
    target: int
    cap: int | None = None


@dataclass(frozen=True)
class VisitFact:
    """What the rule knows of one existing visit."""

    condition: str
    status: str
    enrolled_at: datetime
    slot: int | None = None


@dataclass(frozen=True)
class RuleSpec:
    rule: str = "balanced"
    cutoff_minutes: float = 120.0
    block_size: int | None = None
    seed: int = 0
    blocks: int | None = None


@dataclass
class Tally:
    completed: int = 0
    active: int = 0
    """Under way and younger than the cutoff."""
    stale: int = 0
    """Under way but older than the cutoff (not counted)."""

    @property
    def counted(self) -> int:
        return self.completed + self.active

    def as_dict(self) -> dict[str, int]:
        return {"completed": self.completed, "active": self.active, "stale": self.stale,
                "counted": self.counted}


@dataclass(frozen=True)
class Decision:
    condition: str
    slot: int | None
    reason: str
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per condition what the rule saw (``Tally.as_dict``): the audit row's ``counts``."""


def counts(conditions: Sequence[ConditionSpec], visits: Iterable[VisitFact], now: datetime,
           cutoff_minutes: float) -> dict[str, Tally]:
    """Per condition: completed, counted under way, stale under way."""
    tallies = {c.name: Tally() for c in conditions}
    cutoff = now - timedelta(minutes=cutoff_minutes)
    for v in visits:
        t = tallies.get(v.condition)
        if t is None:  # a condition the file no longer has
            continue
        if v.status == "completed":
            t.completed += 1
        elif v.status in UNDER_WAY:
            if v.enrolled_at > cutoff:
                t.active += 1
            else:
                t.stale += 1
    return tallies


def holds_slot(v: VisitFact, now: datetime, cutoff_minutes: float) -> bool:
    """Whether ``v`` counts (completed, or under way within the cutoff)."""
    return v.status == "completed" or (
        v.status in UNDER_WAY and v.enrolled_at > now - timedelta(minutes=cutoff_minutes))


def _open(c: ConditionSpec, t: Tally) -> bool:
    return c.cap is None or t.counted < c.cap


def balanced(conditions: Sequence[ConditionSpec], tallies: dict[str, Tally]) -> Decision:
    eligible = [c for c in conditions if _open(c, tallies[c.name])]
    seen = {n: t.as_dict() for n, t in tallies.items()}
    if not eligible:
        raise StudyFull("every condition is at its cap ("
                        + ", ".join(f"{c.name} {tallies[c.name].counted}/{c.cap}"
                                    for c in conditions) + ")")
    best = min(eligible, key=lambda c: (tallies[c.name].counted, tallies[c.name].completed))
    low = tallies[best.name].counted
    ties = [c.name for c in eligible if tallies[c.name].counted == low]
    reason = f"fewest counted ({low})" + (f" of {', '.join(ties)}; fewer completed, then "
                                          "file order" if len(ties) > 1 else "")
    return Decision(best.name, None, reason, seen)


def block_size(spec: RuleSpec, n_conditions: int) -> int:
    size = spec.block_size or 2 * n_conditions
    if size % n_conditions:
        raise ValueError(f"block size {size} is no multiple of the {n_conditions} conditions")
    return size


def block_condition(names: Sequence[str], spec: RuleSpec, slot: int) -> str:
    """The condition at ``slot`` of the study's permuted-block list (0-based): block
    ``slot // size`` is a shuffle of ``size / len(names)`` copies of every condition, drawn
    from ``(seed, block)``, so the list is the same on every server and needs no storage."""
    size = block_size(spec, len(names))
    block = slot // size
    cells = [n for n in names for _ in range(size // len(names))]
    random.Random(f"lunaa-block:{spec.seed}:{block}").shuffle(cells)
    return cells[slot % size]


def block_list(conditions: Sequence[ConditionSpec], spec: RuleSpec, visits: Sequence[VisitFact],
               tallies: dict[str, Tally], now: datetime) -> Decision:
    names = [c.name for c in conditions]
    by_name = {c.name: c for c in conditions}
    held = {v.slot for v in visits if v.slot is not None
            and holds_slot(v, now, spec.cutoff_minutes)}
    size = block_size(spec, len(names))
    limit = spec.blocks * size if spec.blocks else None
    slot = 0
    seen = {n: t.as_dict() for n, t in tallies.items()}
    while limit is None or slot < limit:
        if slot not in held:
            name = block_condition(names, spec, slot)
            if _open(by_name[name], tallies[name]):
                freed = any(v.slot == slot for v in visits)
                return Decision(name, slot, f"lowest free slot {slot} (block {slot // size})"
                                + ("; given again, its visit freed it" if freed else ""), seen)
        slot += 1
        if limit is None and slot > len(visits) + size * (len(names) + 1):
            break  # every remaining slot's condition is at its cap
    raise StudyFull("no free slot in the block list below the caps")


def assign(conditions: Sequence[ConditionSpec], spec: RuleSpec, visits: Sequence[VisitFact],
           now: datetime) -> Decision:
    """The next visit's condition (and slot) from the existing visits; :class:`StudyFull`
    when no condition may take one."""
    tallies = counts(conditions, visits, now, spec.cutoff_minutes)
    if spec.rule == "balanced":
        return balanced(conditions, tallies)
    if spec.rule == "block_list":
        return block_list(conditions, spec, visits, tallies, now)
    raise ValueError(f"unknown assignment rule {spec.rule!r}")


def specs_of(study: Any) -> tuple[list[ConditionSpec], RuleSpec]:
    """The rule's view of a :class:`services.studies.models.Study`."""
    a = study.assignment
    return ([ConditionSpec(c.name, c.target, c.cap) for c in study.conditions],
            RuleSpec(a.rule, a.cutoff_minutes, a.block_size, a.seed, a.blocks))
