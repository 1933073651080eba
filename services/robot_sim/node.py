"""Zenoh adapter of robot_sim: one task env per session, states out, actions in, outcomes out.

The pure core is ``session.py`` (:class:`TaskPlan`, :class:`RobotSession`). This module only
routes decoded messages to the sessions and publishes what they answer. It runs in the shared
loop of ``services/common/worker.py``: one worker thread takes ``action`` from a Zenoh FIFO
channel and executes actions in arrival order, ``control`` comes by a Zenoh callback under the
same lock. With ``sim = "pybullet"`` each session has its own physics client (pybullet DIRECT
runs several in one process).

Per step of a session: ``state`` (the state, its possible actions) -> the learner's ``action``
(checked against the current episode, step and state; anything else is rejected and counted) ->
``transition`` (reward, next state, done / truncated) -> at an episode's end ``episode`` (return,
feedback shown, success) -> the next ``state`` (the next step, or the next episode's first
state). Every state the robot enters (an episode's first state after the reset, each next
state, an episode's last) gets a ``camera`` frame tagged with its (episode, step), sent before
the ``state`` (JPEG by default; the pybullet camera with physics, a flat schematic in logic
mode; none for the gridworld). After the protocol's last episode nothing more is sent.

With the camera on, the protocol's ``motion`` shows each action as motion at a pace a person
can follow: the action runs at once, its motion pictures and its outcome are sent at their
times by the worker's deadline thread (:meth:`RobotSimNode.tick`), so a paced session never
holds up the others.
With ``--station NAME`` the node serves only sessions whose controls name that station (and
without one, only sessions started without a station): :class:`Ownership`.
A real robot replaces this service by honouring the same topics (docs/PROTOCOL.md).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from services.common import bus
from services.common.keys import SessionKey, Topic, service_acks_wildcard
from services.common.lifecycle import SessionLifecycle
from services.common.messages import Action, Control, Message, Rejected, Transition, now_ms
from services.common.outbox import HoldingNode, Outbox, SessionHolds
from services.common.ownership import Ownership
from services.common.recorder_watch import RecorderWatch
from services.common.settings import Settings
from services.common.worker import Worker, subscriptions
from services.robot_sim.session import RobotSession, TaskPlan, is_reattach, plan_from_protocol

log = logging.getLogger("services.robot_sim")
SERVICE = "robot_sim"
"""Concurrent sessions of one process (each pybullet session holds a physics client)."""


PlanLoader = Callable[[Control], TaskPlan]


#: What a session's robot offers at the step it waits on: the state's picture, then the state.
_OFFERED = (Topic.CAMERA, Topic.STATE)
_INPUT_TOPICS = (Topic.ACTION,)
_SIDE_TOPICS = (Topic.CONTROL,)
#: What robot_sim subscribes to: its actions, control, and its outbox's own acks. The secure
#: stack's ACL is made from this (services/secure.py; tests/test_acl.py checks it is made of
#: this): a subscription it does not list gets nothing behind that router.
SUBSCRIBES = (*subscriptions(_INPUT_TOPICS, side_topics=_SIDE_TOPICS),
              service_acks_wildcard(SERVICE))
#: The topics it puts (docs/PROTOCOL.md §2), the ACL's puts too.
PUBLISHES = (Topic.STATE, Topic.TRANSITION, Topic.EPISODE, Topic.CAMERA, Topic.HOLD)

class RobotSimNode(HoldingNode):
    """All robot sessions of this process, fed by Zenoh and answering on Zenoh. Sessions
    started under a recorder hold while what they send might not be recorded
    (:class:`~services.common.outbox.HoldingNode`)."""

    def __init__(self, z: zenoh.Session, settings: Settings,
                 plan_loader: PlanLoader | None = None) -> None:
        self.z = z
        self.settings = settings
        self.rs = settings.robot_sim
        self.rejects = bus.RejectCounter(SERVICE)
        self.pubs = Outbox(z, SERVICE, settings.instance, on_acked=self._on_acked,
                           rejects=self.rejects, last_topics=frozenset(_OFFERED))
        """Sends stamped and keeps what a recorder has not acknowledged (common/outbox.py)."""
        self.holds = SessionHolds(SERVICE, settings.instance, self.pubs)
        """Sessions held while what is sent might not be recorded (no recorder alive, too
        much unacknowledged); they go on once everything kept is acknowledged."""
        self.sessions: dict[str, RobotSession] = {}
        self.plan_loader = plan_loader or self.load_plan
        self.transitions = 0
        self.owners = Ownership("station", settings.station)
        """Sessions of other stations (their controls name another): ignored silently."""
        self.lifecycle = SessionLifecycle(
            self.owners, self.sessions, self.holds, start=self._start,
            reattach=self._reattach, pause=RobotSession.pause,
            # A learner that lost the session takes it up from the resume's handover
            # (Control.handover): the state is not sent again (one per step in the record).
            resume=lambda rs, _c, now: rs.resume(now), stop=self._stopped,
            # another station's session: held by mistake before, freed
            free=lambda sid, _c: self._stop(sid), started_again=self._started_again,
            unknown_hint=lambda c: (" (a resume with the protocol and the episode re-attaches "
                                    "a restarted robot_sim)" if c.command == "resume" else ""))
        """What a ``control`` does to the sessions (services/common/lifecycle.py)."""
        self.lock = threading.RLock()  # held by the worker around process()
        self._plans: dict[tuple[str | None, int | None], tuple[object, TaskPlan]] = {}
        """(protocol name, run) -> the protocol object a plan was made of, and that plan: made
        again only when the loader gives another object (its file changed)."""

    def _go_on(self, sid: str) -> None:
        """After a hold: an action that came meanwhile is executed now, paced outcomes due are
        sent. The state it waits in is not sent again: the learner has it, and the recorder
        has it from the resend (one state per step in the record)."""
        rs = self.sessions[sid]
        now = now_ms()
        self._publish(sid, rs.resume(now) + rs.due(now))

    def load_plan(self, c: Control) -> TaskPlan:
        from services.protocols import load_protocol_cached

        protocol = load_protocol_cached(c.protocol or "", self.settings.protocol_dir)
        key = (c.protocol, c.run)
        made = self._plans.get(key)
        if made is None or made[0] is not protocol:  # a plan is frozen: shared by sessions
            made = self._plans[key] = (protocol, plan_from_protocol(protocol, c.run))
        return made[1]

    def _start(self, sid: str, c: Control, from_episode: int | None = None) -> list[Message]:
        try:
            plan = self.plan_loader(c)
        except Exception as exc:  # noqa: BLE001 - a bad protocol rejects this start only
            raise Rejected("bad_protocol", f"{c.protocol!r}: {exc}") from None
        index = 0 if from_episode is None else from_episode - plan.first_episode
        if not 0 <= index < len(plan.episodes):
            last = plan.first_episode + len(plan.episodes) - 1
            raise Rejected("bad_episode", f"episode {from_episode} is not in the plan "
                           f"({plan.first_episode}..{last})")
        self._stop(sid)
        if len(self.sessions) >= self.rs.max_sessions:
            raise Rejected("too_many_sessions", f"{len(self.sessions)} sessions running")
        env = plan.make_env(self.rs)
        pace = plan.action_pace_s if self.rs.action_pace_s is None else self.rs.action_pace_s
        n_motion = plan.motion_frames if self.rs.motion_frames is None else self.rs.motion_frames
        rs = self.sessions[sid] = RobotSession(sid, plan, env, seed=c.seed or 0,
                                                camera=self.rs if self.rs.camera else None,
                                                pace_s=pace, motion_frames=n_motion)
        rs.index = index - 1  # begin() moves on to the episode at ``index``
        self.holds.start(sid)
        log.info("session %s %s: %s, %d episodes, %s sim", sid,
                 "started" if from_episode is None else f"re-attached at episode {from_episode}",
                 c.protocol, len(plan.episodes),
                 self.rs.sim if plan.kind == "sorting" else plan.kind)
        return rs.begin()

    def _started_again(self, sid: str) -> list[Message]:
        """The start of a session this robot runs by that start, again: nothing is reset. A
        robot waiting for the action of a state puts that state (and its picture) again as it
        was sent, stamp and all, for a learner that never got it: a start is sent again for
        a session that did not get going. The learner ignores a state it has; a recorder that
        stored it acknowledges the copy."""
        rs = self.sessions[sid]
        waiting = not (rs.paused or rs.finished or rs.scheduled or rs.held is not None
                       or sid in self.held_for_recorder)
        if waiting and (again := self.pubs.send_again(sid, _OFFERED)):
            log.info("session %s: its waiting state put again (%d messages)", sid, again)
        return []

    @property
    def duplicate_starts(self) -> int:
        """Starts of a session running here by the same start: ignored (the lifecycle's)."""
        return self.lifecycle.duplicate_starts

    def _reattach(self, sid: str, c: Control, _now: float) -> list[Message] | None:
        """This process was restarted and lost the session: play the episode it was in again
        from its start (the learner discards the interrupted episode)."""
        if not is_reattach(c) or c.episode is None:
            return None
        out = self._start(sid, c, from_episode=c.episode)
        self.lifecycle.note_started(sid, c)  # a start again of it resets nothing either
        return out

    def _stopped(self, sid: str) -> None:
        self._stop(sid)
        log.info("session %s stopped", sid)

    def _stop(self, sid: str) -> None:
        self.holds.stop(sid)
        self.lifecycle.forget(sid)
        old = self.sessions.pop(sid, None)
        if old is not None:
            old.close()
            self.pubs.forget(sid)

    def handle(self, key: SessionKey, msg: Message, now: float = 0.0) -> list[Message]:
        """What to send now for ``msg`` (``now``: epoch ms; paced outcomes come by tick)."""
        sid = key.session_id
        if isinstance(msg, Control):
            return self.lifecycle.control(sid, msg, now)
        if self.owners.is_foreign(sid):
            return []
        if isinstance(msg, Action):
            rs = self.sessions.get(sid)
            if rs is None:
                raise Rejected("unknown_session", f"action for unknown session {sid!r}")
            return rs.handle_action(msg, now)
        return []

    def process(self, key: SessionKey, msg: Message, more: bool = False) -> float | None:
        """Handle one message and publish what follows from it now, in order (a state's camera
        frame before the state); return when the rest of a paced action is due (epoch ms).

        All but the last message are batched; the last one flushes them (express) unless more
        input is queued (``more``)."""
        self._publish(key.session_id, self.handle(key, msg, now_ms()), more)
        rs = self.sessions.get(key.session_id)
        if rs is not None and isinstance(msg, Control) and msg.command == "start":
            # its first round's transition, declared once the input queued is handled
            # (Outbox.prepare), not by every session's first round at once
            self.pubs.prepare(key.session_id, (Topic.TRANSITION.value,), batch=True)
        return rs.next_due_ms() if rs is not None else None

    def _publish(self, sid: str, out: list[Message], more: bool = False) -> None:
        for i, m in enumerate(out):
            self.pubs.send(m, batch=more or i < len(out) - 1)
        if out:
            self._check_hold_if_full(sid)
        if not any(isinstance(m, Transition) for m in out):
            return
        self.transitions += 1
        rs = self.sessions.get(sid)
        if rs is not None and rs.finished and not rs.scheduled:
            log.info("session %s: all %d episodes played", rs.session_id, len(rs.plan.episodes))

    def tick(self, now: float) -> float | None:
        """Send what paced actions have due (their motion frames, then their outcome); return
        the next such time (epoch ms). Nothing here waits: the worker wakes for each."""
        nxt: float | None = None
        for sid, rs in list(self.sessions.items()):
            if not rs.scheduled or sid in self.held_for_recorder:
                continue  # held: its outcome is sent once a recorder is back
            self._publish(sid, rs.due(now))
            d = rs.next_due_ms()
            if d is not None:
                nxt = d if nxt is None else min(nxt, d)
        return nxt

    def close(self) -> None:
        for sid in list(self.sessions):
            self._stop(sid)


def main(settings: Settings, stop: threading.Event | None = None,
         on_ready: Callable[[RobotSimNode], None] | None = None) -> None:
    """Run the robot_sim service until ``stop`` is set; ``on_ready(node)`` once it is up."""
    stop = stop or threading.Event()
    with bus.open_session(settings.zenoh) as z:
        node = RobotSimNode(z, settings)
        # REMOTE: robot_sim's own states and transitions do not come back to it
        worker = Worker(z, node, _INPUT_TOPICS, side_topics=_SIDE_TOPICS, name=SERVICE,
                        allowed_origin=zenoh.Locality.REMOTE, drain=node.pubs.when_idle)
        node.pubs.listen()  # the recorder's acks, before the recorder is watched for
        node.recorder = RecorderWatch(z, node.on_recorder)
        from services.protocols import warm_protocols  # the protocol files, validated

        warm_protocols(settings.protocol_dir)  # before it is up: no first start parses one
        if settings.robot_sim.camera:  # and none imports the imaging library (45 ms here)
            import PIL.Image
            import PIL.ImageDraw  # noqa: F401

            PIL.Image.preinit()  # its image formats (21 ms at the first picture's save)
        _tokens = bus.declare_tokens(z, SERVICE, settings.instance, settings.station)
        log.info("robot_sim %s up (%s sim, camera %s, station %s)", settings.instance,
                 settings.robot_sim.sim, "on" if settings.robot_sim.camera else "off",
                 settings.station or "none: the default stack")
        if on_ready is not None:
            on_ready(node)
        try:
            worker.run(stop)
        finally:
            node.close()
        del _tokens
