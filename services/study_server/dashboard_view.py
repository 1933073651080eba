"""What a dashboard socket sends beside the raw events: the session's names and plan, the status
each control leads to, and whether each advice was right, judged by the task's own code."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from services.study_server.frames import STATUS_AFTER
from services.study_server.protocol_catalog import labels
from services.timing.bound import DEFAULT_WARN_MS, timing_summary
from storage.models import ACTIVE_STATUSES, FINAL_STATUSES

if TYPE_CHECKING:
    from services.protocols import Protocol
    from services.robot_sim.sorting import SortingEnv

#: Advice requests remembered per socket to judge the advice that answers them.
MAX_REQUESTS = 512
#: The advice fields the timing card is made of (services/timing/bound.py timing_summary).
TIMING_KEYS = ("rt_bound_ms", "onset_source", "frame_interval_ms", "frames_dropped",
               "frames_dropped_after_onset",
               "clock_resolution_ms", "cross_origin_isolated", "clock_offset_ms",
               "clock_offset_bound_ms", "clock_drift_ppm")


class DashboardView:
    """One dashboard socket's view of a session: built from its protocol, fed events in order.

    ``env`` is the sorting task's pure environment (:class:`~services.robot_sim.sorting.SortingEnv`)
    built from the protocol; its ``optimal_action`` decides whether an advised action was right
    (the paper's correct / incorrect advice, Sec. IV-B). Without a sorting protocol nothing is
    judged (``None``).
    """

    def __init__(self, protocol: Protocol | None = None, status: str = "created") -> None:
        self.protocol = protocol
        self.status = status
        """The session's status as this socket last told it (a final one stays)."""
        self.env = _sorting_env(protocol)
        self._request_state: dict[str, int] = {}
        self._timing: dict[str, dict[str, Any]] = {}  # request_id -> its advice's timing
        self.warn_ms = float(protocol.advice.rt_bound_warn_ms) if protocol is not None \
            else DEFAULT_WARN_MS

    def add_advice(self, payload: dict[str, Any]) -> None:
        """One recorded advice for the timing card (each request once: the replay's advice
        come again among the latest events)."""
        rid = str(payload.get("request_id"))
        self._timing.pop(rid, None)  # kept in recording order
        self._timing[rid] = {k: payload.get(k) for k in TIMING_KEYS}

    def timing(self) -> dict[str, Any]:
        """The timing card's frame: RT bound median / p95, clock offset and drift, dropped
        frames, and the warning at the protocol's ``advice.rt_bound_warn_ms``."""
        return {"type": "timing", **timing_summary(self._timing.values(), self.warn_ms)}

    def set_status(self, status: str) -> None:
        """The row's status (after the replay) or one the server set itself (``finished``)."""
        self.status = status

    def hello(self, *, session_id: str, status: str, last_seq: int,
              holds: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        """The first frame: status, state and action names, the protocol's box labels and the
        words for each name (``labels``, as the tablet's ``hello``: both pages say "Go to the
        blue box", study_server/protocol_catalog.py), the
        episodes the protocol plans (0-based ``episode`` as stored; pages show
        ``episode + 1``) and every ``hold`` the services recorded (a recorder gap, however long
        ago: the replay has only the latest events)."""
        p = self.protocol
        episodes = [{"episode": e.index, "run": e.run, "run_name": e.run_name,
                     "object_id": e.object_id, "advice": e.advice,
                     "familiarisation": e.familiarisation} for e in p.plan()] if p else []
        env = self.env
        return {"type": "session", "session_id": session_id, "status": status,
                "last_seq": last_seq, "protocol": p.name if p is not None else None,
                "state_names": list(env.state_names) if env is not None else [],
                "action_names": list(env.action_names) if env is not None else [],
                "boxes": [{"id": b.id, "label": b.label} for b in (p.boxes if p else ())],
                "labels": labels(p) if p is not None else {"actions": {}, "states": {}},
                "episodes": episodes, "holds": list(holds or []),
                "active_statuses": list(ACTIVE_STATUSES)}

    def correct(self, state_id: Any, action: Any) -> bool | None:
        """Whether advising ``action`` in ``state_id`` is the task's optimal action."""
        env = self.env
        if env is None or not isinstance(state_id, int) or not isinstance(action, int) \
                or not 0 <= state_id < len(env.state_names):
            return None
        return bool(env.optimal_action(state_id) == action)

    def frames(self, seq: int, topic: str, payload: dict[str, Any]) -> list[dict[str, Any]]:
        """The frames of one committed event: the event (advice and action labelled with
        ``advice_correct``), and after a control the status it led to. A stopped or finished
        session stays so: the ``stop`` the server puts on the bus after ``finished`` (so that
        the services free the session) changes nothing on the page."""
        frame = event_frame(seq, topic, payload)
        if topic == "advice_request":
            rid, sid = payload.get("request_id"), payload.get("state_id")
            if isinstance(rid, str) and isinstance(sid, int):
                self._request_state[rid] = sid
                if len(self._request_state) > MAX_REQUESTS:
                    self._request_state.pop(next(iter(self._request_state)))
        elif topic == "advice":
            state = self._request_state.get(str(payload.get("request_id")))
            frame["advice_correct"] = self.correct(state, payload.get("action"))
            self.add_advice(payload)
            return [frame, self.timing()]
        elif topic == "action":
            advised = payload.get("advised_action")
            frame["advice_correct"] = (None if advised is None
                                       else self.correct(payload.get("state_id"), advised))
        elif topic == "control":
            status = STATUS_AFTER.get(str(payload.get("command")))
            if status is not None and self.status not in FINAL_STATUSES:
                self.status = status
                return [frame, {"type": "status", "status": status}]
        return [frame]


def event_frame(seq: int, topic: str, payload: dict[str, Any]) -> dict[str, Any]:
    return {"type": "event", "seq": seq, "topic": topic, "payload": payload}


def _sorting_env(protocol: Protocol | None) -> SortingEnv | None:
    if protocol is None or protocol.task != "sorting":
        return None
    from services.robot_sim.factory import protocol_sorting_env

    return protocol_sorting_env(protocol)
