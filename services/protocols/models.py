"""Study protocols (Ex.1A, Ex.1B, Ex.2 of Sec. IV-B) as validated data files, and their loader."""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from services.common.ids import ShortName
from services.common.messages import PROTOCOL_NAME_PATTERN
from services.common.variants import DEFAULT_VARIANT, check_variant
from services.protocols.files import lab_dirs, lab_files, packaged
from services.timing.bound import DEFAULT_WARN_MS

PACKAGE = "services.protocols"
ENV_DIR = "LUNAA_PROTOCOL_DIR"
SUFFIXES = (".yaml", ".yml", ".json")
NAME = re.compile(PROTOCOL_NAME_PATTERN)

Weight = Literal["HIGH", "LOW"]
"""What the arm senses once it lifts an object: the sorting criterion (Sec. IV-B)."""
Ident = ShortName


class _Strict(BaseModel):
    # Lab files are hand-written: a misspelt field must be an error, not silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True)


class Box(_Strict):
    """A box the robot can drop into; ``GO-TO-BOX-<id>`` moves there."""

    id: int = Field(ge=1)
    """1..k, the box number of the sorting env's actions and states."""
    label: str = Field(min_length=1)
    """What the participant reads on the box (Ex.1: a colour; Ex.2: light / medium / heavy)."""
    colour: str | None = None
    """Colour of the label, if it has one (Ex.1's false colour prior)."""


Material = Literal["feathers", "stones", "screws"]
"""A filling the pybullet scene can draw (``services/robot_sim/textures.py``)."""


class Layer(_Strict):
    """One layer of what a clear container visibly holds (Ex.2's fillings)."""

    material: Material
    level: float = Field(gt=0, le=1)
    """Share of the container's height the layer fills; layers stack from the bottom."""


class SortObject(_Strict):
    """One object: what the participant sees (colour, filling) and the hidden weight."""

    id: Ident
    colour: str = Field(min_length=1)
    filling: str = Field(min_length=1)
    """Visible content, e.g. ``feathers (full)``; ``opaque`` when nothing can be seen."""
    weight: Weight
    """True weight class as the arm senses it (HIGH / LOW); decides the correct box."""
    weight_class: str | None = None
    """The designer's nominal class (Ex.2: light / medium / heavy), for records and pages."""
    mass_kg: float | None = Field(default=None, gt=0)
    """Hidden mass in the physics scene; must agree with ``weight`` and the threshold."""
    known_from_familiarisation: bool = False
    """True for objects the participant advised in a familiarisation run (Ex.2)."""
    contents: list[Layer] = Field(default_factory=list)
    """What the scene shows inside the object, bottom layer first, so ``filling`` can be seen:
    e.g. ``[{material: stones, level: 0.45}, {material: feathers, level: 0.45}]`` for "half
    stones, half feathers". Empty (the default): an opaque block in ``colour`` (Ex.1)."""

    @field_validator("contents")
    @classmethod
    def _levels(cls, v: list[Layer]) -> list[Layer]:
        total = sum(layer.level for layer in v)
        if total > 1.0001:
            raise ValueError(f"the layers' levels add up to {total:g}; at most 1 fits")
        return v


class Run(_Strict):
    """A run: consecutive episodes, one object sorted per episode."""

    name: str = Field(min_length=1)
    familiarisation: bool = False
    episodes: list[Ident] = Field(min_length=1)
    """Object id sorted in each episode of the run, in order."""
    instructions: str | None = None
    """Shown when the run begins (overrides nothing: the protocol's text stays available)."""


class AdvicePhase(_Strict):
    """When advice is asked for and how long the robot waits for it."""

    episodes: int | None = Field(default=None, ge=0)
    """Advice is requested in episodes 0 .. episodes-1 of the session; null means every one."""
    timeout_ms: float | None = Field(default=30_000.0, gt=0)
    """Without advice after this long the robot acts on its own (Algorithm 1 without advice);
    null: advice is always awaited, as in the paper's Ex.1."""
    countdown_ms: float | None = Field(default=10_000.0, gt=0)
    """With a timeout, the tablet shows a countdown over its last this-many ms; null: the whole
    time. Unused without a timeout."""
    rt_bound_warn_ms: float = Field(default=DEFAULT_WARN_MS, gt=0, le=10_000)
    """The dashboard's timing card warns when an advice's RT bound exceeds this (ms;
    docs/PROTOCOL.md "Timing of an advice"). Default 20: above one 60 Hz frame, so a tablet that
    reports the options' paint passes and one that reports only frames (Safari, Firefox) is
    flagged."""


class Motion(_Strict):
    """How robot_sim shows its actions while a camera is on, so that a person can follow them."""

    action_pace_s: float = Field(default=0.0, ge=0, le=30)
    """Shortest time one action takes to show: its motion pictures are spread over it and its
    outcome (transition, the next state's picture, the state) follows at its end, e.g. 1 s so
    the robot-alone run can be watched. 0: at once. Applies to every action, advised or not."""
    frames: int = Field(default=0, ge=0, le=12)
    """Pictures of each action's motion (``camera`` frames with ``motion: true``; the pybullet
    scene draws them, the logic schematic has none)."""


class GridworldTask(_Strict):
    """A gridworld session (Sec. IV-A) served like the sorting task."""

    layout: str = "default"
    """Name of a layout in services/robot_sim/layouts (without .txt)."""
    episodes: int = Field(default=100, ge=1)


class PlannedEpisode(BaseModel):
    """One episode of the session in order, as services play it."""

    model_config = ConfigDict(frozen=True)
    index: int
    run: int
    run_name: str
    familiarisation: bool
    object_id: str | None
    advice: bool
    """Whether advice is requested in this episode."""


class Protocol(_Strict):
    """One study protocol; a lab adds one by adding a file (docs/PROTOCOL.md)."""

    name: str
    title: str = Field(min_length=1)
    description: str = ""
    task: Literal["sorting", "gridworld"] = "sorting"
    default_variant: str = DEFAULT_VARIANT
    """Learner variant when the start command names none (the study server records it in the
    session's row and names it in the start; a learner given a start without one uses this)."""
    boxes: list[Box] = Field(default_factory=list)
    correct_box: dict[Weight, int] = Field(default_factory=dict)
    """Box id that is correct for each sensed weight (+10; any other box -10)."""
    objects: list[SortObject] = Field(default_factory=list)
    runs: list[Run] = Field(default_factory=list)
    gridworld: GridworldTask | None = None
    advice: AdvicePhase = Field(default_factory=AdvicePhase)
    feedback_after_episode: bool
    """Whether the participant is told after each episode if the object was sorted correctly."""
    may_reject_advice: bool
    """Whether the robot may reject advice (Eq. 14); only Ex.2 in the paper."""
    max_steps_per_episode: int = Field(default=10, ge=1)
    weight_threshold_kg: float = Field(default=0.6, gt=0)
    """The arm senses HIGH above this mass."""
    motion: Motion = Field(default_factory=Motion)
    """The robot's actions as motion on the tablet (robot_sim settings may override the pace)."""
    instructions: str = Field(min_length=1)
    """Text shown to the participant before the session."""

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not NAME.match(v):
            raise ValueError("lower-case letters, digits, '-' and '_' only")
        return v

    @field_validator("default_variant")
    @classmethod
    def _variant(cls, v: str) -> str:
        return check_variant(v)

    @model_validator(mode="after")
    def _consistent(self) -> Protocol:
        if self.task == "gridworld":
            self._check_gridworld()
        else:
            self._check_sorting()
        n = self.n_episodes
        if self.advice.episodes is not None and self.advice.episodes > n:
            raise ValueError(f"advice.episodes: {self.advice.episodes} > the {n} episodes")
        return self

    def _check_gridworld(self) -> None:
        if self.gridworld is None:
            raise ValueError("gridworld: required when task is gridworld")
        for field in ("boxes", "objects", "runs", "correct_box"):
            if getattr(self, field):
                raise ValueError(f"{field}: not used by the gridworld task")

    def _check_sorting(self) -> None:
        if self.gridworld is not None:
            raise ValueError("gridworld: only for task gridworld")
        for field in ("boxes", "objects", "runs"):
            if not getattr(self, field):
                raise ValueError(f"{field}: the sorting task needs at least one")
        ids = [b.id for b in self.boxes]
        if len(ids) < 2 or sorted(ids) != list(range(1, len(ids) + 1)):
            raise ValueError(f"boxes: ids must be 1..k with k >= 2, got {ids}")
        for w in ("HIGH", "LOW"):
            if w not in self.correct_box:
                raise ValueError(f"correct_box.{w}: missing")
            if self.correct_box[w] not in ids:  # type: ignore[index]
                raise ValueError(f"correct_box.{w}: no box {self.correct_box[w]}")  # type: ignore[index]
        seen: set[str] = set()
        for i, o in enumerate(self.objects):
            if o.id in seen:
                raise ValueError(f"objects.{i}.id: duplicate {o.id!r}")
            seen.add(o.id)
            if o.mass_kg is not None and (o.mass_kg > self.weight_threshold_kg) != (
                    o.weight == "HIGH"):
                raise ValueError(f"objects.{i}.mass_kg: {o.mass_kg} kg is sensed as "
                                 f"{'HIGH' if o.mass_kg > self.weight_threshold_kg else 'LOW'} "
                                 f"(threshold {self.weight_threshold_kg} kg), not {o.weight}")
        shown: set[str] = set()
        for r, run in enumerate(self.runs):
            for e, oid in enumerate(run.episodes):
                if oid not in seen:
                    raise ValueError(f"runs.{r}.episodes.{e}: unknown object {oid!r}")
                obj = self.object(oid)
                if run.familiarisation:
                    shown.add(oid)
                    if not obj.known_from_familiarisation:
                        raise ValueError(f"runs.{r}.episodes.{e}: {oid!r} is shown in "
                                         "familiarisation but not known_from_familiarisation")
        for i, o in enumerate(self.objects):
            if o.known_from_familiarisation and o.id not in shown:
                raise ValueError(f"objects.{i}.known_from_familiarisation: no familiarisation "
                                 f"run shows {o.id!r}")

    # --- derived views ------------------------------------------------------------------------
    def object(self, object_id: str) -> SortObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"protocol {self.name!r} has no object {object_id!r}")

    def correct_box_for(self, object_id: str) -> int:
        """Box id where ``object_id`` earns +10."""
        return self.correct_box[self.object(object_id).weight]

    @property
    def n_boxes(self) -> int:
        return len(self.boxes)

    @property
    def n_states(self) -> int:
        """3 weights (EMPTY, HIGH, LOW) x (home, object, k boxes): 12 with 2 boxes, 15 with 3."""
        return 3 * (self.n_boxes + 2) if self.task == "sorting" else 0

    @property
    def n_actions(self) -> int:
        """Sorting: GO-TO-OBJECT, GRASP, DROP and one GO-TO-BOX per box; 0 for a gridworld."""
        return 3 + self.n_boxes if self.task == "sorting" else 0

    def task_size(self) -> tuple[int, int]:
        """(states, actions) of the task's Discrete spaces: ids at or above are not its own."""
        if self.task == "gridworld":
            from services.robot_sim.gridworld import Action, load_layout

            assert self.gridworld is not None
            return load_layout(self.gridworld.layout).n_cells, len(Action)
        return self.n_states, self.n_actions

    @property
    def n_episodes(self) -> int:
        if self.task == "gridworld":
            return self.gridworld.episodes if self.gridworld else 0
        return sum(len(r.episodes) for r in self.runs)

    def advice_in(self, episode: int) -> bool:
        return self.advice.episodes is None or episode < self.advice.episodes

    def plan(self) -> list[PlannedEpisode]:
        """Every episode of the session in order, with its run and whether advice is asked."""
        if self.task == "gridworld":
            return [PlannedEpisode(index=i, run=0, run_name="gridworld", familiarisation=False,
                                   object_id=None, advice=self.advice_in(i))
                    for i in range(self.n_episodes)]
        out = []
        for r, run in enumerate(self.runs):
            for oid in run.episodes:
                i = len(out)
                out.append(PlannedEpisode(index=i, run=r, run_name=run.name,
                                          familiarisation=run.familiarisation, object_id=oid,
                                          advice=self.advice_in(i)))
        return out


def planned_episodes(protocol: Protocol, run: int | None = None) -> list[PlannedEpisode]:
    """The episodes a session of ``protocol`` plays, in order: every one of ``protocol.plan()``,
    or, when its start named a ``run`` (``Control.run``), only that run's.

    The episodes keep their session-wide numbers (``PlannedEpisode.index``), so the advice phase
    means the same either way. The one rule for robot_sim's plan, the study server's "finished"
    and the offline jobs' "complete"; ValueError for a run the protocol does not have.
    """
    plan = protocol.plan()
    if run is None:
        return plan
    n_runs = len(protocol.runs) if protocol.task == "sorting" else 1
    if not 0 <= run < n_runs:
        raise ValueError(f"run {run}: protocol {protocol.name!r} has runs 0..{n_runs - 1}")
    return [p for p in plan if p.run == run]


# --- loading ----------------------------------------------------------------------------------
class ProtocolError(ValueError):
    """A protocol that cannot be used; every line names the file and the field path."""

    def __init__(self, source: str, errors: list[tuple[str, str]]) -> None:
        self.source = source
        self.errors = errors
        super().__init__("\n".join(f"{source}: {loc}: {msg}" if loc else f"{source}: {msg}"
                                   for loc, msg in errors))


class UnknownProtocol(ProtocolError, LookupError):
    """No protocol of that name in the lab's directories or the package."""


def _errors(err: ValidationError) -> list[tuple[str, str]]:
    out = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        out.append((loc, msg))
    return out


def parse_protocol(text: str, source: str = "<string>", *, name: str | None = None) -> Protocol:
    """Validate a YAML (or JSON) protocol text; ``name`` defaults the ``name`` field."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "YAML"
        raise ProtocolError(source, [(where, str(getattr(err, "problem", None) or err))]) from None
    if not isinstance(data, dict):
        raise ProtocolError(source, [("", "the file must hold a mapping of protocol fields")])
    if name is not None:
        data.setdefault("name", name)
        if data["name"] != name:
            raise ProtocolError(source, [("name", f"{data['name']!r} differs from the file "
                                                  f"name {name!r}")])
    try:
        return Protocol.model_validate(data)
    except ValidationError as err:
        raise ProtocolError(source, _errors(err)) from None


def load_protocol_file(path: str | os.PathLike[str]) -> Protocol:
    """The protocol in the file at ``path``, parsed and validated once per version of the file.

    Parsing and validating the YAML takes several ms (tens on a loaded machine), and the study
    server looks a session's protocol up on its event path (which episode ends it), the services
    at every session start. So a parsed protocol is kept, keyed on the file's path, size and
    modification time (:func:`_parsed_file`): a lab's edit is seen at the next call, and an
    unchanged file costs one ``stat``. Errors are not kept (the next call reads the file
    again). The returned object is shared; it is frozen (pydantic ``frozen=True``).
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as err:
        raise ProtocolError(p.name, [("", f"cannot read {p}: {err.strerror or err}")]) from None
    return _parsed_file(os.fspath(p.absolute()), st.st_mtime_ns, st.st_size, st.st_ino)


@functools.lru_cache(maxsize=256)
def _parsed_file(path: str, _mtime_ns: int, _size: int, _ino: int) -> Protocol:
    """:func:`load_protocol_file`'s cache: one entry per (path, version of the file)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ProtocolError(p.name, [("", f"cannot read {p}: {err.strerror or err}")]) from None
    return parse_protocol(text, p.name, name=p.stem)


def protocol_dirs(directory: str | os.PathLike[str] | None = None) -> list[Path]:
    """The lab's protocol directories: ``directory``, then ``$LUNAA_PROTOCOL_DIR`` (os.pathsep)."""
    return lab_dirs(directory, ENV_DIR)


def _lab_files(directory: str | os.PathLike[str] | None) -> dict[str, Path]:
    return lab_files(protocol_dirs(directory), SUFFIXES, NAME)


def _packaged() -> dict[str, Any]:
    return packaged(PACKAGE)


def protocol_location(name: str, directory: str | os.PathLike[str] | None = None
                      ) -> tuple[Any, bool] | None:
    """Where protocol ``name`` is read from and whether it is a built-in one: a lab
    directory's file first (a Path), else the packaged file; None for an unknown name."""
    lab = _lab_files(directory)
    if name in lab:
        return lab[name], False
    where = _packaged().get(name)
    return None if where is None else (where, True)


def list_protocols(directory: str | os.PathLike[str] | None = None) -> list[str]:
    """Names of every protocol: the built-in ones and the lab's (a lab file may replace one)."""
    return sorted(set(_packaged()) | set(_lab_files(directory)))


def load_protocol(name_or_path: str | os.PathLike[str],
                  directory: str | os.PathLike[str] | None = None) -> Protocol:
    """A protocol by name (lab directories first, then built-in) or by file path."""
    text = os.fspath(name_or_path)
    if "/" in text or os.sep in text or text.endswith(SUFFIXES):
        return load_protocol_file(text)
    return load_protocol_named(text, directory)


def load_protocol_named(name: str, directory: str | os.PathLike[str] | None = None) -> Protocol:
    """A protocol by name only: a lab directory's file, else a built-in one, never a path.

    What the services use for a name that came over the bus or HTTP: a name that does not
    match :data:`NAME` (``/dev/zero``, ``../x``) is unknown, so no other file is ever read."""
    text = str(name)
    if not NAME.match(text):
        raise UnknownProtocol(text[:64] or "<empty>",
                              [("", "not a protocol name (lower-case letters, digits, '_', '-')")])
    found = protocol_location(text, directory)
    if found is not None:
        where, _built_in = found
        if isinstance(where, Path):  # a lab's file, or an installed package's: cached
            return load_protocol_file(where)
        return parse_protocol(where.read_text(encoding="utf-8"), f"{text}.yaml", name=text)
    raise UnknownProtocol(text or "<empty>", [("", "unknown protocol; known: "
                                               + ", ".join(list_protocols(directory)))])


def warm_protocols(directory: str | os.PathLike[str] | None = None) -> list[str]:
    """Parse every protocol once (the lab's and the built-in ones), so that a service's first
    start of a session finds its protocol parsed: that start held the learner's lock about 0.1 s
    on a quiet host (the module's import and the YAML), 0.3 s at 200 sessions starting at once,
    while every other session's decision waited. A file that does not parse is left for the
    start that names it (which refuses it); returns the names parsed."""
    done = []
    for name in list_protocols(directory):
        try:
            load_protocol_named(name, directory)
        except ProtocolError:
            continue
        done.append(name)
    return done


def load_protocol_cached(name: str, directory: str | os.PathLike[str] | None = None) -> Protocol:
    """:func:`load_protocol_named` (a name, never a path). Kept for its callers: every loader
    now reuses a parsed protocol while its file is unchanged (:func:`load_protocol_file`)."""
    return load_protocol_named(name, directory)
