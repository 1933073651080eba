"""The robotic sorting task of Sec. IV-B as a Gymnasium environment (pure logic, no physics)."""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from services.robot_sim.gridworld import Tables
from services.robot_sim.render import (
    JPEG_QUALITY,
    Encoding,
    draw_schematic,
    encode_png,
    schematic_frame,
)

REWARD_CORRECT = 10.0
REWARD_WRONG = -10.0
REWARD_STEP = 0.0
MAX_STEPS = 10
GO_TO_OBJECT, GRASP, DROP = 0, 1, 2
AT_HOME, AT_OBJECT = 0, 1
MASS_KG = {"HIGH": 1.0, "LOW": 0.2}
"""Default hidden masses of the physics scene per sensed weight class."""
THRESHOLD_KG = 0.6
"""Default threshold of the arm's weight sensing: heavier is HIGH."""
IMAGE_SIZE = (640, 480)
"""Default camera picture (width, height): sharp on a 10-inch tablet."""
MOTION_FRAMES = 4
"""Default number of pictures of an arm motion (``render_motion``)."""


class Weight(IntEnum):
    """Weight on the arm, the first state factor; HIGH / LOW become known only once lifted."""

    EMPTY = 0
    HIGH = 1
    LOW = 2


def sensed_weight(weight_class: str, high_classes: Sequence[str] = ("high", "heavy")) -> Weight:
    """The arm's HIGH / LOW for a protocol's weight class (case-insensitive).

    ``high_classes`` lists the classes above the sensing threshold; every other class is LOW.
    Ex.2's light / medium / heavy: medium is LOW by default, pass ``("heavy", "medium")`` to
    put the threshold below it.
    """
    name = weight_class.strip().lower()
    if not name or name == "empty":
        raise ValueError(f"weight class {weight_class!r} is not an object's weight")
    return Weight.HIGH if name in {c.lower() for c in high_classes} else Weight.LOW


def weight_from_mass(mass_kg: float, threshold_kg: float = THRESHOLD_KG) -> Weight:
    """HIGH if ``mass_kg`` is above the sensing threshold, else LOW."""
    if not mass_kg > 0:
        raise ValueError(f"mass {mass_kg!r} kg must be positive")
    return Weight.HIGH if mass_kg > threshold_kg else Weight.LOW


@dataclass(frozen=True)
class SortObject:
    """One object to sort: what the participant sees (colour, filling) and the hidden weight.

    ``weight`` is what the arm senses once it lifts the object (HIGH or LOW) and decides the
    correct box; ``mass_kg`` is the physics scene's hidden mass (default by ``weight``);
    ``weight_class`` is the protocol's own class name (e.g. "medium"), for records only;
    ``contents`` are the visible layers of a clear container, bottom first, as (material,
    level) with levels in (0, 1] summing to at most 1 (the protocol's ``contents``; empty for
    an opaque object).
    """

    weight: Weight
    colour: str = "blue"
    filling: str = "none"
    name: str = ""
    mass_kg: float | None = None
    weight_class: str = ""
    known: bool = True
    contents: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        w = self.weight
        if isinstance(w, str):
            w = Weight[w.upper()]
        object.__setattr__(self, "weight", Weight(w))
        if self.weight == Weight.EMPTY:
            raise ValueError("an object's weight is HIGH or LOW, not EMPTY")
        if self.mass_kg is not None and not self.mass_kg > 0:
            raise ValueError(f"mass {self.mass_kg!r} kg must be positive")
        layers = tuple((str(m), float(level)) for m, level in self.contents)
        object.__setattr__(self, "contents", layers)
        if any(not 0 < level <= 1 for _, level in layers) or sum(lv for _, lv in layers) > 1.0001:
            raise ValueError(f"contents {layers!r}: levels must be in (0, 1] and sum to at most 1")

    @property
    def mass(self) -> float:
        return self.mass_kg if self.mass_kg is not None else MASS_KG[self.weight.name]


class MotionStep(NamedTuple):
    """``step``'s five results and the encoded pictures of the motion (``render_motion``)."""

    observation: int
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    frames: list[bytes]


@dataclass(frozen=True)
class SortingTables:
    """Per-state data for learners and advisors: ``valid[s, a]`` (Algorithm 1 line 1), names."""

    valid: np.ndarray
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    box_labels: tuple[str, ...]
    start_states: np.ndarray
    max_steps: int


_VALID_TABLES: dict[tuple[type, int], np.ndarray] = {}
"""(env class, box count) -> its ``valid`` table (:meth:`SortingEnv._valid_table`)."""


@functools.lru_cache(maxsize=16)
def _action_enum(action_names: tuple[str, ...]) -> type[IntEnum]:
    """The ``Action`` enum of an env with these action names (one class per box count, not
    one per env: making an enum class costs about 0.3 ms)."""
    return IntEnum(  # type: ignore[return-value]
        "SortingAction", [(n.replace("-", "_"), i) for i, n in enumerate(action_names)])


class SortingEnv(gym.Env[int, int]):
    """Sorting one object into one of k boxes (Sec. IV-B; k = 2 in Ex.1A/B, 3 in Ex.2).

    - Positions: ``AT-HOME`` = 0, ``AT-OBJECT`` = 1, ``AT-BOX-j`` = 1 + j for j = 1..k.
    - Observation: ``Discrete(3 * (k + 2))``, state ``s = weight * (k + 2) + position`` with
      weight EMPTY = 0, HIGH = 1, LOW = 2; named ``"<WEIGHT>/<POSITION>"``, e.g.
      ``"EMPTY/AT-HOME"`` = 0, ``"HIGH/AT-BOX-2"``. 12 states with 2 boxes, 15 with 3.
    - Actions: ``Discrete(k + 3)``: GO-TO-OBJECT = 0, GRASP = 1, DROP = 2, GO-TO-BOX-j = 2 + j.
      Boxes keep generic names; ``box_labels`` (e.g. "light", "medium", "heavy") are what the
      participant reads on them, ``box_colours`` the colour of their signs (Ex.1), if any.
    - Possible actions (``tables.valid``; impossible ones get Q = -inf in the learner):
      GO-TO-OBJECT with an empty gripper anywhere but at the object; GRASP with an empty
      gripper at the object (lifts it: the weight HIGH / LOW is sensed and becomes part of the
      state); GO-TO-BOX-j anywhere but at box j, empty or holding; DROP holding an object at a
      box. An impossible action passed to ``step`` leaves the state unchanged, gives the step
      reward and sets ``info["invalid_action"]`` (the way a gridworld wall does).
    - Rewards: +10 for dropping the object into its correct box, -10 for any other box (both
      terminate: one episode sorts one object); every other step 0 (the paper names only
      +-10). The step that reaches ``max_steps`` (default 10) without a drop truncates.
    - Start: always ``EMPTY/AT-HOME``; the object comes from ``reset(options={"object":
      SortObject(...)})``, else the next of the constructor's ``objects`` (cycled), else a
      random HIGH or LOW object from ``np_random``.
    - Pictures: ``render()`` (``render_mode`` "ansi" or "rgb_array"), ``render_frame()`` the
      picture encoded (PNG or JPEG, ``image_size``), ``render_motion(a, n)`` a step plus
      pictures of the arm on its way (none here; the pybullet env draws them). Logic mode
      draws a flat schematic.
    - Correct box: ``correct_box`` maps the sensed weight (HIGH / LOW) to a box number 1..k
      (default HIGH -> 1, LOW -> 2). Ex.2's three boxes with three protocol weight classes keep
      the paper's 15 states: the arm senses only HIGH / LOW by its threshold (see
      :func:`sensed_weight`), so two classes share a sensed weight and a box; a box that no
      weight maps to is always wrong.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(self, n_boxes: int = 2, correct_box: Mapping[Weight | str, int] | None = None,
                 box_labels: Sequence[str] | None = None,
                 objects: Sequence[SortObject] | None = None, max_steps: int = MAX_STEPS,
                 step_reward: float = REWARD_STEP, render_mode: str | None = None,
                 image_size: tuple[int, int] = IMAGE_SIZE,
                 box_colours: Sequence[str | None] | None = None) -> None:
        if n_boxes < 2:
            raise ValueError(f"n_boxes must be at least 2, got {n_boxes}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of ansi, rgb_array")
        self.n_boxes = n_boxes
        self.n_positions = n_boxes + 2
        self.correct_box = self._check_mapping(correct_box or {Weight.HIGH: 1, Weight.LOW: 2})
        labels = tuple(box_labels) if box_labels else tuple(f"box {j}" for j in self.boxes)
        if len(labels) != n_boxes:
            raise ValueError(f"{len(labels)} box labels for {n_boxes} boxes")
        self.box_labels = labels
        self._labelled = bool(box_labels)  # "Go to the blue box"; without labels "Go to box 1"
        colours = tuple(box_colours) if box_colours else (None,) * n_boxes
        if len(colours) != n_boxes:
            raise ValueError(f"{len(colours)} box colours for {n_boxes} boxes")
        self.box_colours: tuple[str | None, ...] = colours
        """Colour of each box's sign (Ex.1), None for a plain one (Ex.2)."""
        if min(image_size) < 16:
            raise ValueError(f"image_size {image_size!r} is smaller than 16 x 16")
        self.image_size = image_size
        self.objects = tuple(objects or ())
        self.max_steps = max_steps
        self.step_reward = step_reward
        self.render_mode = render_mode
        self.position_names = ("AT-HOME", "AT-OBJECT", *(f"AT-BOX-{j}" for j in self.boxes))
        self.action_names = ("GO-TO-OBJECT", "GRASP", "DROP",
                             *(f"GO-TO-BOX-{j}" for j in self.boxes))
        self.Action = _action_enum(self.action_names)
        self.state_names = tuple(f"{w.name}/{p}" for w in Weight for p in self.position_names)
        # Discrete is typed Space[np.int64]; the env returns plain ints, which Discrete accepts.
        self.observation_space = spaces.Discrete(len(self.state_names))  # type: ignore[assignment]
        self.action_space = spaces.Discrete(len(self.action_names))  # type: ignore[assignment]
        self.tables = SortingTables(self._valid_table(), self.state_names, self.action_names,
                                    self.box_labels, np.array([0]), max_steps)
        self._next_object = 0
        self.object = self.objects[0] if self.objects else SortObject(Weight.HIGH)
        self._state = 0
        self._steps = 0
        self.last_box: int | None = None

    # --- indexing ---------------------------------------------------------------------------
    @property
    def boxes(self) -> range:
        return range(1, self.n_boxes + 1)

    def state_id(self, weight: Weight | str | int, position: int | str) -> int:
        """``s = weight * (k + 2) + position``; position as index or name like "AT-BOX-1"."""
        w = Weight[weight.upper()] if isinstance(weight, str) else Weight(weight)
        pos = self.position_names.index(position) if isinstance(position, str) else position
        if not 0 <= pos < self.n_positions:
            raise ValueError(f"position {position!r} is not one of {self.position_names}")
        return int(w) * self.n_positions + pos

    def decode(self, s: int) -> tuple[Weight, int]:
        """The (weight, position) of state ``s``."""
        if not 0 <= s < len(self.state_names):
            raise ValueError(f"state {s!r} is not in 0..{len(self.state_names) - 1}")
        w, pos = divmod(int(s), self.n_positions)
        return Weight(w), pos

    def state_by_name(self, name: str) -> int:
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ValueError(f"unknown state {name!r}") from None

    def action_by_name(self, name: str) -> int:
        try:
            return self.action_names.index(name)
        except ValueError:
            raise ValueError(f"unknown action {name!r}; one of {self.action_names}") from None

    def go_to_box(self, j: int) -> int:
        if j not in self.boxes:
            raise ValueError(f"box {j} is not one of 1..{self.n_boxes}")
        return 2 + j

    def box_by_label(self, label: str) -> int:
        """The number 1..k of the box with this label (case-insensitive), e.g. for colour priors."""
        labels = [lb.lower() for lb in self.box_labels]
        if label.lower() not in labels:
            raise ValueError(f"no box labelled {label!r}; labels are {self.box_labels}")
        return labels.index(label.lower()) + 1

    def box_of(self, a: int) -> int | None:
        """The box number of a GO-TO-BOX action, else None."""
        return a - 2 if a > DROP else None

    # --- what the pages show --------------------------------------------------------------
    def _box_words(self, j: int) -> str:
        return f"the {self.box_labels[j - 1]} box" if self._labelled else f"box {j}"

    def action_label(self, a: int) -> str:
        """What the tablet's button and the dashboard say for action ``a``: a box by its
        label ("Go to the blue box"; "Go to box 1" without labels), else the name in words
        ("Go to object", "Grasp", "Drop")."""
        box = self.box_of(a)
        if box is not None:
            return f"Go to {self._box_words(box)}"
        return self.action_names[a].replace("-", " ").capitalize()

    def state_label(self, s: int) -> str:
        """What the dashboard says for state ``s``, its box as :meth:`action_label` names it:
        "HIGH, at the light box", "EMPTY, at home", "LOW, at object"."""
        w, pos = self.decode(s)
        where = self._box_words(pos - 1) if pos > AT_OBJECT else \
            self.position_names[pos].removeprefix("AT-").lower()
        return f"{w.name}, at {where}"

    @property
    def state(self) -> int:
        return self._state

    # --- the MDP ----------------------------------------------------------------------------
    def _check_mapping(self, mapping: Mapping[Weight | str, int]) -> dict[Weight, int]:
        out: dict[Weight, int] = {}
        for key, box in mapping.items():
            w = Weight[key.upper()] if isinstance(key, str) else Weight(key)
            if w == Weight.EMPTY:
                raise ValueError("correct_box maps HIGH / LOW, not EMPTY")
            if int(box) not in self.boxes:
                raise ValueError(f"correct box {box!r} for {w.name} is not one of "
                                 f"1..{self.n_boxes}")
            out[w] = int(box)
        missing = {Weight.HIGH, Weight.LOW} - set(out)
        if missing:
            raise ValueError(f"correct_box has no box for {sorted(m.name for m in missing)}")
        return out

    def possible(self, s: int, a: int) -> bool:
        """Whether action a can be carried out in state s (the spec sheet's rules)."""
        w, pos = self.decode(s)
        empty = w == Weight.EMPTY
        if a == GO_TO_OBJECT:
            return empty and pos != AT_OBJECT
        if a == GRASP:
            return empty and pos == AT_OBJECT
        if a == DROP:
            return not empty and pos > AT_OBJECT
        return 0 <= a < len(self.action_names) and pos != 1 + (a - 2)

    def _build_valid(self) -> np.ndarray:
        n_s, n_a = len(self.state_names), len(self.action_names)
        return np.array([[self.possible(s, a) for a in range(n_a)] for s in range(n_s)])

    def _valid_table(self) -> np.ndarray:
        """:meth:`_build_valid`, made once per class and box count (it depends on nothing
        else; half of a session's start in robot_sim was this and the action enum): a copy."""
        key = (type(self), self.n_boxes)
        table = _VALID_TABLES.get(key)
        if table is None:
            table = _VALID_TABLES[key] = self._build_valid()
            table.setflags(write=False)
        return table.copy()

    def transition(self, s: int, a: int, lifted: Weight) -> tuple[int, float, bool]:
        """Next state, reward, terminated, when GRASP would sense ``lifted``."""
        if not self.possible(s, a):
            return s, self.step_reward, False
        w, pos = self.decode(s)
        if a == GO_TO_OBJECT:
            return self.state_id(w, AT_OBJECT), self.step_reward, False
        if a == GRASP:
            return self.state_id(lifted, AT_OBJECT), self.step_reward, False
        if a == DROP:
            box = pos - 1
            good = self.correct_box[w] == box
            return (self.state_id(Weight.EMPTY, pos),
                    REWARD_CORRECT if good else REWARD_WRONG, True)
        return self.state_id(w, 1 + (a - 2)), self.step_reward, False

    def mdp_tables(self, weight: Weight) -> Tables:
        """The deterministic MDP for an object of this weight, as gridworld ``Tables``."""
        n_s, n_a = len(self.state_names), len(self.action_names)
        nxt = np.zeros((n_s, n_a), dtype=np.int64)
        rew = np.zeros((n_s, n_a))
        term = np.zeros((n_s, n_a), dtype=bool)
        for s in range(n_s):
            for a in range(n_a):
                nxt[s, a], rew[s, a], term[s, a] = self.transition(s, a, weight)
        return Tables(nxt, rew, term, self.tables.valid, self.tables.start_states,
                      self.max_steps)

    def optimal_action(self, s: int) -> int:
        """The one optimal action in s (the state holds the sensed weight): a scripted advisor."""
        w, pos = self.decode(s)
        if w == Weight.EMPTY:
            return GRASP if pos == AT_OBJECT else GO_TO_OBJECT
        box = self.correct_box[w]
        return DROP if pos == 1 + box else self.go_to_box(box)

    def correct_box_for(self, obj: SortObject) -> int:
        return self.correct_box[obj.weight]

    # --- Gymnasium API ----------------------------------------------------------------------
    def _info(self, **extra: Any) -> dict[str, Any]:
        return {"state_name": self.state_names[self._state],
                "action_mask": self.tables.valid[self._state].astype(np.int8),
                "object": self.object.name, "step": self._steps, **extra}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "object" in options:
            obj = options["object"]
            if not isinstance(obj, SortObject):
                raise TypeError(f"options['object'] must be a SortObject, got {type(obj)!r}")
            self.object = obj
        elif self.objects:
            self.object = self.objects[self._next_object % len(self.objects)]
            self._next_object += 1
        else:
            w = Weight.HIGH if self.np_random.random() < 0.5 else Weight.LOW
            self.object = SortObject(w, colour="grey", name=f"random {w.name.lower()}")
        if "state" in options and int(options["state"]) not in self.tables.start_states:
            raise ValueError(f"state {options['state']} is not a start state")
        self._state, self._steps, self.last_box = 0, 0, None
        return self._state, self._info()

    def _lifted(self) -> Weight:
        """The weight GRASP senses; the physics env overrides this with the simulation."""
        return self.object.weight

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        a = int(action)
        if not 0 <= a < len(self.action_names):  # Discrete(n).contains, without its overhead
            raise ValueError(f"action {action!r} is not in 0..{len(self.action_names) - 1}")
        s = self._state
        extra: dict[str, Any] = {"action_name": self.action_names[a]}
        if not self.possible(s, a):
            extra["invalid_action"] = True
            s2, reward, terminated = s, self.step_reward, False
        else:
            lifted = self._lifted() if a == GRASP else Weight.EMPTY
            s2, reward, terminated = self.transition(s, a, lifted)
            if terminated:
                box = self.decode(s)[1] - 1
                self.last_box = box
                extra.update(box=box, correct_box=self.correct_box_for(self.object),
                             correct=reward > 0)
        self._steps += 1
        truncated = not terminated and self._steps >= self.max_steps
        self._state = s2
        return s2, reward, terminated, truncated, self._info(**extra)

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            return f"{self.state_names[self._state]} ({self.object.name or 'object'})"
        if self.render_mode == "rgb_array":
            return self.schematic()
        return None

    def _places(self) -> tuple[int, int, bool]:
        """Where the gripper and the object are (schematic places: 0 home, 1 object, 1 + j),
        and whether the gripper holds it."""
        w, pos = self.decode(self._state)
        held = w != Weight.EMPTY
        return pos, (1 + self.last_box if self.last_box is not None
                     else pos if held else AT_OBJECT), held

    def schematic(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """A flat top-view picture (boxes, object, gripper) for pages in logic mode."""
        pos, at, held = self._places()
        return draw_schematic(self.box_labels, pos, at, self.object.colour,
                              self.object.filling, width or self.image_size[0],
                              height or self.image_size[1], self.box_colours,
                              self.object.contents, held)

    @property
    def motion_size(self) -> tuple[int, int]:
        """Size of the motion pictures (``render_motion``; the logic env draws none)."""
        return self.image_size

    def render_png(self) -> bytes:
        """The current picture as PNG bytes (schematic here; the camera in the physics env)."""
        return encode_png(self.schematic())

    def render_frame(self, encoding: Encoding = "jpeg", quality: int = JPEG_QUALITY) -> bytes:
        """The current picture (``image_size``) encoded as PNG or JPEG; each distinct
        schematic is drawn and encoded once (``render.schematic_frame``)."""
        pos, at, held = self._places()
        return schematic_frame(tuple(self.box_labels), tuple(self.box_colours), pos, at,
                               self.object.colour, self.object.filling,
                               tuple(self.object.contents), tuple(self.image_size),
                               encoding, quality, held)

    def render_motion(self, action: int, n_frames: int = MOTION_FRAMES,
                      encoding: Encoding = "jpeg", quality: int = JPEG_QUALITY) -> MotionStep:
        """``step(action)`` and the pictures of the arm on its way: none without physics."""
        if n_frames < 0:
            raise ValueError(f"n_frames {n_frames!r} must be 0 or more")
        return MotionStep(*self.step(action), [])


gym.register(id="lunaa/Sorting-v0", entry_point="services.robot_sim.sorting:SortingEnv")
