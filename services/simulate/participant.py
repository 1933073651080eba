"""Participant model of Sec. IV-B: colour prior (Ex.1), feedback learning (Ex.1B), Ex.2 uncertainty.

Pure: numpy random draws in, advice and response times out; no I/O.

- Ex.1 (boxes with colour labels): task-structure advice (GO-TO-OBJECT, GRASP) is right except
  for rare lapses (which also, per episode, send the object to another box than the rule's);
  the box is chosen by a *sorting rule*, first the false colour prior (the box
  whose label colour is the object's colour). With feedback (Ex.1B) a negative outcome lowers
  the participant's confidence and, with probability ``p_switch``, makes it try another rule
  (the opposite colour, or one of the two weight -> box mappings read off the sensed weight the
  tablet shows); a positive outcome raises the confidence again. Uncertainty of sorting advice
  is ``1 - confidence``; it is 0 in Ex.1A, where no feedback is given.
- Ex.2 (boxes labelled by weight class): objects known from familiarisation go to the box of
  their class (feathers -> light, stones -> heavy) up to rare lapses; unknown objects go to the
  box their filling suggests (the protocol's ``weight_class``) with probability ``p_intuition``,
  else to another box at random, and their advice is uncertain (uncertainty 1).
- Response times are lognormal around the paper's medians (:data:`RT_MEDIANS_MS`), scaled by
  the participant's speed; an uncertain advice takes ``UNCERTAIN_RT_FACTOR ** u`` longer
  (the Ex.2 ratio 2.56 s / 1.17 s of unknown to known objects).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

Category = Literal["non_sorting", "sorting", "sorting_known", "sorting_unknown"]
#: Median response times (ms) of Sec. IV-B.2 by protocol and advice category.
RT_MEDIANS_MS: dict[str, dict[str, float]] = {
    "ex1a": {"non_sorting": 1810.0, "sorting": 1600.0},
    "ex1b": {"non_sorting": 1810.0, "sorting": 1600.0},
    "ex2": {"non_sorting": 1270.0, "sorting_known": 1170.0, "sorting_unknown": 2560.0},
}
UNCERTAIN_RT_FACTOR = 2560.0 / 1170.0
"""RT of fully uncertain sorting advice over certain advice (Ex.2 unknown vs known objects)."""
MIN_RT_MS = 250.0
"""No human taps faster than this; lognormal draws below are clipped."""
RULES = ("colour", "opposite", "weight", "weight_swapped")
"""Ex.1 sorting rules: label colour = object colour, the other colour, HIGH -> box 1 / LOW ->
box 2 (the protocol's hidden criterion), and the reverse mapping."""


@dataclass(frozen=True)
class Traits:
    """One participant's fixed characteristics, drawn from a population by :meth:`draw`."""

    speed: float = 1.0
    """Multiplies every median RT (lognormal across participants, median 1)."""
    rt_sigma: float = 0.35
    """Within-participant sigma of log RT."""
    lapse: float = 0.02
    """Probability of a wrong task-structure (or known-object) advice."""
    p_switch: float = 0.4
    """Ex.1B: probability to try another sorting rule after negative feedback."""
    p_intuition: float = 0.7
    """Ex.2: probability to follow the filling's intuition for an unknown object."""
    face_jitter: float = 0.0018
    """Per-frame AU noise (intensity units); FB is about 11 x this for OpenFace's 14 AUs."""
    expressiveness: float = 1.0
    """Scales the size of facial expressions (bursts) of uncertainty."""

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Traits:
        return cls(speed=float(np.exp(rng.normal(0.0, 0.15))),
                   rt_sigma=float(rng.uniform(0.28, 0.42)),
                   lapse=float(rng.uniform(0.0, 0.04)),
                   p_switch=float(rng.uniform(0.2, 0.6)),
                   p_intuition=float(rng.uniform(0.55, 0.85)),
                   face_jitter=float(0.0018 * np.exp(rng.normal(0.0, 0.25))),
                   expressiveness=float(np.exp(rng.normal(0.0, 0.3))))


@dataclass(frozen=True)
class ProtocolView:
    """What a participant knows of a protocol: boxes, objects, episode schedule, feedback."""

    name: str
    box_labels: dict[int, str]
    box_colours: dict[int, str]
    objects: dict[str, dict[str, Any]]
    """Object id -> {colour, filling, weight_class, known}."""
    episode_objects: list[str | None]
    feedback: bool
    kind: Literal["colour", "weight_class"]

    @classmethod
    def of(cls, protocol: Any) -> ProtocolView:
        """From a :class:`services.protocols.Protocol` (sorting task)."""
        if protocol.task != "sorting":
            raise ValueError(f"protocol {protocol.name!r}: simulated participants need a "
                             "sorting task")
        labels = {b.id: b.label.lower() for b in protocol.boxes}
        colours = {b.id: (b.colour or b.label).lower() for b in protocol.boxes}
        objects = {o.id: {"colour": o.colour.lower(), "filling": o.filling,
                          "weight_class": (o.weight_class or "").lower(),
                          "known": o.known_from_familiarisation} for o in protocol.objects}
        kind: Literal["colour", "weight_class"] = (
            "colour" if all(o["colour"] in colours.values() for o in objects.values())
            else "weight_class")
        return cls(protocol.name, labels, colours, objects,
                   [p.object_id for p in protocol.plan()], protocol.feedback_after_episode, kind)

    def rt_table(self) -> dict[str, float]:
        default = "ex1a" if self.kind == "colour" else "ex2"
        return RT_MEDIANS_MS.get(self.name, RT_MEDIANS_MS[default])


@dataclass
class Decision:
    """One advice: the chosen option, its drawn response time and how uncertain it was."""

    action: int
    action_name: str
    response_time_ms: float
    uncertainty: float
    category: Category
    rule: str | None = None
    state: str = ""
    """The state as the participant took it (``UNKNOWN/...`` when the weight was not shown)."""


@dataclass
class Participant:
    """A simulated participant for one session of one protocol."""

    view: ProtocolView
    traits: Traits
    rng: np.random.Generator
    rule: str = "colour"
    confidence: float = 1.0
    switches: int = 0
    _targets: dict[int, int] = field(default_factory=dict)
    """Episode -> the box this participant decided on (drawn once per episode)."""
    _weights: dict[int, str] = field(default_factory=dict)
    """Episode -> the sensed weight the tablet showed once the object was lifted."""

    # --- advice -------------------------------------------------------------------------------
    def advise(self, episode: int, state_name: str | None,
               options: list[tuple[int, str]]) -> Decision:
        """The advice for one request: ``options`` are ``(action id, name)`` as on the tablet."""
        if not options:
            raise ValueError("an advice request without options")
        names = {n: a for a, n in options}
        weight, pos = _split(state_name, names, len(self.view.box_labels))
        if weight in ("HIGH", "LOW"):
            self._weights[episode] = weight
        elif weight == "UNKNOWN":
            weight = self._weights.get(episode, "UNKNOWN")
        oid = self.view.episode_objects[episode] if 0 <= episode < len(
            self.view.episode_objects) else None
        if weight == "EMPTY":
            want = "GRASP" if pos == "AT-OBJECT" else "GO-TO-OBJECT"
            name = self._lapse(want, names, self.traits.lapse)
            return self._decision(names, name, "non_sorting", 0.0, f"{weight}/{pos}")
        box, u, category = self._target(episode, oid, weight)
        want = "DROP" if pos == f"AT-BOX-{box}" else f"GO-TO-BOX-{box}"
        if want not in names:  # e.g. the state was not shown: any box move
            want = next((n for n in names if n.startswith("GO-TO-BOX-")), options[0][1])
        return self._decision(names, want, category, u, f"{weight}/{pos}")

    def _decision(self, names: dict[str, int], name: str, category: Category,
                  u: float, state: str) -> Decision:
        return Decision(names[name], name, self.response_time(category, u), u, category,
                        self.rule if self.view.kind == "colour" else None, state)

    def _lapse(self, want: str, names: dict[str, int], p: float) -> str:
        others = [n for n in names if n != want]
        if want in names and (not others or self.rng.random() >= p):
            return want
        return str(self.rng.choice(others)) if others else want

    def _target(self, episode: int, oid: str | None, weight: str) -> tuple[int, float, Category]:
        obj = self.view.objects.get(oid or "", {})
        boxes = sorted(self.view.box_labels)
        if self.view.kind == "colour":
            category: Category = "sorting"
            u = 0.0 if not self.view.feedback else 1.0 - self.confidence
            if episode not in self._targets:
                box = self._rule_box(obj.get("colour", ""), weight, boxes)
                if self.rng.random() < self.traits.lapse:  # a slip against the own rule
                    box = int(self.rng.choice([b for b in boxes if b != box]))
                self._targets[episode] = box
            return self._targets[episode], u, category
        known = bool(obj.get("known"))
        category = "sorting_known" if known else "sorting_unknown"
        if episode not in self._targets:
            intuition = self._box_labelled(obj.get("weight_class", ""), boxes)
            if known:
                box = intuition
                if self.rng.random() < self.traits.lapse:
                    box = int(self.rng.choice([b for b in boxes if b != box]))
            elif self.rng.random() < self.traits.p_intuition:
                box = intuition
            else:
                box = int(self.rng.choice([b for b in boxes if b != intuition]))
            self._targets[episode] = box
        return self._targets[episode], 0.0 if known else 1.0, category

    def _box_labelled(self, label: str, boxes: list[int]) -> int:
        for b in boxes:
            if self.view.box_labels[b] == label:
                return b
        return int(self.rng.choice(boxes))

    def _rule_box(self, colour: str, weight: str, boxes: list[int]) -> int:
        by_colour = next((b for b in boxes if self.view.box_colours[b] == colour), boxes[0])
        if self.rule == "colour":
            return by_colour
        if self.rule == "opposite":
            return next(b for b in boxes if b != by_colour) if len(boxes) > 1 else by_colour
        if weight not in ("HIGH", "LOW"):
            return by_colour
        first, second = boxes[0], boxes[-1]
        high = first if self.rule == "weight" else second
        return high if weight == "HIGH" else (second if high == first else first)

    # --- response time ------------------------------------------------------------------------
    def response_time(self, category: Category, uncertainty: float = 0.0) -> float:
        """RT (ms), lognormal around the participant's median for this category."""
        table = self.view.rt_table()
        median = table.get(category, table.get("sorting", table.get("sorting_known", 1500.0)))
        if category == "sorting_unknown":
            median = table["sorting_unknown"]
            uncertainty = 0.0  # the table's median already holds the uncertainty
        median *= self.traits.speed * UNCERTAIN_RT_FACTOR ** uncertainty
        rt = median * float(np.exp(self.rng.normal(0.0, self.traits.rt_sigma)))
        return max(MIN_RT_MS, rt)

    # --- feedback -----------------------------------------------------------------------------
    def feedback(self, episode: int, success: bool | None) -> None:
        """The episode's outcome as the tablet shows it (Ex.1B / Ex.2 feedback)."""
        if success is None or self.view.kind != "colour":
            return
        if success:
            self.confidence += 0.5 * (1.0 - self.confidence)
            return
        self.confidence *= 0.4
        if self.rng.random() < self.traits.p_switch:
            self.rule = str(self.rng.choice([r for r in RULES if r != self.rule]))
            self.switches += 1


def _split(state_name: str | None, names: dict[str, int], n_boxes: int) -> tuple[str, str]:
    """(weight, position) from ``EMPTY/AT-HOME``; from the options when the tablet shows no state
    (the request can reach the server before its state). The options give the position and
    whether the arm holds the object (see SortingEnv's possible actions), not the weight:
    that is ``UNKNOWN`` then."""
    if state_name and "/" in state_name:
        weight, pos = state_name.split("/", 1)
        return weight, pos
    boxes = {int(n.rsplit("-", 1)[1]) for n in names if n.startswith("GO-TO-BOX-")}
    missing = [b for b in range(1, n_boxes + 1) if b not in boxes]
    if "GRASP" in names:
        return "EMPTY", "AT-OBJECT"
    if "DROP" in names:
        return "UNKNOWN", f"AT-BOX-{missing[0]}" if missing else "AT-BOX-?"
    if "GO-TO-OBJECT" in names:
        return "EMPTY", f"AT-BOX-{missing[0]}" if missing else "AT-HOME"
    return "UNKNOWN", "AT-OBJECT"
