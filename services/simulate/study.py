"""``lunaa simulate --study NAME``: whole visits through the real stack, as a participant and
an experimenter would do them: enrolment over the experimenter REST, then on the visit's
tablet REST consent, questionnaire answers (drawn), each run (Begin, then the session's tablet
socket with the simulated participant of services/simulate/driver.py), the experimenter's
continue at every break, the end. With ``dropout`` P a visit is abandoned (by the
experimenter's REST) with probability P, before a step drawn at random after its consent.

Visits run one at a time per station (none named: one at a time), so the completed visits
per condition stay within one of each other under balanced assignment whatever drops out.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.simulate.driver import Interrupted, SimConfig, play_session, run_in_order

log = logging.getLogger("services.simulate")
#: How long a visit's tablet waits for the server to move past a finished run.
STEP_WAIT_S = 30.0


@dataclass
class StudyConfig:
    study: str
    participants: int
    dropout: float = 0.0
    seed: int = 0
    speed: str = "fast"
    prefix: str = "sim"
    stations: tuple[str, ...] = ()


@dataclass
class VisitResult:
    code: str
    visit_id: int
    condition: str
    status: str = "enrolled"
    dropout_before: int | None = None
    """The step index the visit was abandoned before (None: no dropout drawn)."""
    sessions: list[str] = field(default_factory=list)
    answers: int = 0
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def draw_answers(q: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """A simulated participant's answers to a questionnaire as the tablet shows it: every
    required item, about half of the optional ones."""
    out: dict[str, Any] = {}
    for item in q["items"]:
        if not item["required"] and rng.random() < 0.5:
            continue
        kind = item["type"]
        if kind == "single":
            out[item["id"]] = item["options"][int(rng.integers(len(item["options"])))]["value"]
        elif kind == "multiple":
            values = [o["value"] for o in item["options"]]
            top = item.get("max_choices") or len(values)
            n = int(rng.integers(max(item.get("min_choices") or 0, 1), top + 1))
            out[item["id"]] = [str(v) for v in rng.choice(values, size=n, replace=False)]
        elif kind == "likert":
            out[item["id"]] = int(rng.integers(1, item["points"] + 1))
        elif kind == "number":
            lo, hi = float(item["min"]), float(item["max"])
            out[item["id"]] = int(rng.integers(int(np.ceil(lo)), int(np.floor(hi)) + 1)) \
                if item.get("integer") else round(float(rng.uniform(lo, hi)), 2)
        elif kind == "text":
            out[item["id"]] = "simulated answer"[: item.get("max_length", 200)]
    return out


class Visitor:
    """One simulated participant's visit, over the visit's tablet REST."""

    def __init__(self, api: Any, cfg: StudyConfig, index: int, zenoh_session: Any,
                 station: str | None, announce: Callable[[str], None] | None,
                 abort: threading.Event | None = None) -> None:
        self.api, self.cfg, self.index, self.z = api, cfg, index, zenoh_session
        self.station, self.announce = station, announce
        self.abort = abort or threading.Event()
        """Ctrl-C: the visit stops where it is (its session stopped, the visit left open)."""
        self.rng = np.random.default_rng([cfg.seed, index, 17])
        self.code = f"{cfg.prefix}-{index + 1:02d}"

    def run(self) -> VisitResult:
        t0 = time.monotonic()
        body: dict[str, Any] = {"code": self.code, "kind": "simulated"}
        if self.station is not None:
            body["station"] = self.station
        v = self.api.call("POST", f"/api/studies/{self.cfg.study}/visits", body)
        result = VisitResult(self.code, int(v["id"]), str(v["condition"]))
        n = len(v["steps"])
        if self.rng.random() < self.cfg.dropout:  # before one of the steps after consent
            result.dropout_before = int(self.rng.integers(1, n - 1)) if n > 2 else 1
        if self.announce is not None:
            self.announce(f"{self.code} visit {result.visit_id}: {result.condition}"
                          + (f", drops out before step {result.dropout_before}"
                             if result.dropout_before is not None else ""))
        try:
            self._steps(v, result)
        except Exception as err:  # noqa: BLE001 - one broken visit must not end the batch
            result.errors.append(f"{type(err).__name__}: {str(err).splitlines()[0]}")
            log.error("visit %s (%s) failed: %r", result.visit_id, self.code, err)
        final = self.api.call("GET", f"/api/visits/{result.visit_id}")
        result.status = str(final["status"])
        result.sessions = [str(s["id"]) for s in final["sessions"]]
        result.seconds = round(time.monotonic() - t0, 2)
        return result

    def _steps(self, v: dict[str, Any], result: VisitResult) -> None:
        from services.protocols import load_protocol

        code, vid = v["join_code"], v["id"]
        path = f"/api/visit/{code}"
        for _ in range(4 * len(v["steps"]) + 4):
            if self.abort.is_set():
                raise Interrupted("interrupted")
            view = self.api.call("GET", path)
            if view["step"] is None or view["final"]:
                return
            i, step = view["step_index"], view["step"]
            if result.dropout_before is not None and i >= result.dropout_before:
                self.api.call("POST", f"/api/visits/{vid}/abandon",
                              {"reason": "simulated dropout"})
                return
            kind = step["kind"]
            if kind == "consent":
                self.api.call("POST", f"{path}/consent", {
                    "step_index": i, "version": step["consent"]["version"], "given": True})
            elif kind == "questionnaire":
                answers = draw_answers(step["questionnaire"], self.rng)
                self.api.call("POST", f"{path}/answers", {"step_index": i, "answers": answers})
                result.answers += len(answers)
            elif kind == "break":  # the experimenter continues the visit
                self.api.call("POST", f"/api/visits/{vid}/continue")
            elif kind == "run":
                self._run(path, i, vid, result, load_protocol)
            elif kind == "end":
                return
        raise RuntimeError(f"visit {vid} did not reach its end")

    def _run(self, path: str, i: int, vid: int, result: VisitResult, load: Any) -> None:
        view = self.api.call("POST", f"{path}/run", {"step_index": i})
        exp = self.api.call("GET", f"/api/visits/{vid}")
        s = exp["session"]
        if s is None:  # finished already and moved on
            return
        step = exp["step"]
        cfg = SimConfig(protocol=step["protocol"], participants=1, seed=self.cfg.seed,
                        speed=self.cfg.speed, prefix=self.cfg.prefix)
        r = play_session(self.api, cfg, self.index, self.z, load(step["protocol"]),
                         str(s["id"]), str(s["join_code"]), str(step.get("variant")),
                         self.code, None, self.announce, s["tablet_url"], self.abort)
        result.errors += r.errors
        if self.abort.is_set():  # Ctrl-C: its session was stopped, the visit goes no further
            return
        # the server moves the visit on once it has the session finished
        deadline = time.monotonic() + STEP_WAIT_S
        while time.monotonic() < deadline:
            view = self.api.call("GET", path)
            if view["step_index"] != i or view["step_state"] == "interrupted":
                return
            time.sleep(0.1)
        raise RuntimeError(f"visit {vid} stayed at run step {i} after its session")


def simulate_study(api: Any, cfg: StudyConfig, zenoh_session: Any,
                   progress: Callable[[VisitResult], None] | None = None,
                   announce: Callable[[str], None] | None = None) -> list[VisitResult]:
    """Every participant's visit, one at a time per station; results in participant order."""
    if cfg.participants < 1:
        raise ValueError(f"--participants {cfg.participants}: must be at least 1")
    if not 0.0 <= cfg.dropout < 1.0:
        raise ValueError(f"--dropout {cfg.dropout}: must be in [0, 1)")
    free: queue.Queue[str | None] = queue.Queue()
    for name in cfg.stations or (None,):
        free.put(name)

    def one(i: int) -> Callable[[threading.Event], VisitResult]:
        def visit(abort: threading.Event) -> VisitResult:
            station = free.get()
            try:
                if abort.is_set():  # Ctrl-C while it waited for a station
                    raise Interrupted("interrupted before its visit")
                return Visitor(api, cfg, i, zenoh_session, station, announce, abort).run()
            finally:
                free.put(station)
        return visit

    # Ctrl-C: no further visit starts, the ones under way stop theirs (run_in_order)
    return run_in_order(len(cfg.stations), [one(i) for i in range(cfg.participants)],
                        progress)


def audit_report(api: Any, study: Any, results: list[VisitResult]) -> dict[str, Any]:
    """Completed visits per condition (the server's count over the whole study), their
    largest difference, and which visits the assignment audit does not explain: each visit
    needs an ``assigned`` row naming its condition, and each that ended early (refused,
    abandoned, withdrawn) a ``freed`` row after it."""
    summary = api.call("GET", f"/api/studies/{study.name}")
    done = {c["name"]: int(c["completed"]) for c in summary["conditions"]}
    audit = api.call("GET", f"/api/studies/{study.name}/assignments")
    visits = api.call("GET", f"/api/studies/{study.name}/visits")
    unexplained = []
    for v in visits:
        rows = [a for a in audit if a["visit_id"] == v["id"]]
        assigned = [a for a in rows if a["event"] in ("assigned", "reassigned")]
        ok = bool(assigned) and assigned[-1]["result"] == v["condition"]
        if v["ended_early"]:
            ok = ok and any(a["event"] == "freed" and a["id"] > assigned[-1]["id"]
                            for a in rows)
        if not ok:
            unexplained.append(v["id"])
    return {"completed": done, "difference": max(done.values()) - min(done.values()),
            "abandoned": sum(1 for r in results if r.status == "abandoned"),
            "visits_in_study": len(visits), "unexplained": unexplained}
