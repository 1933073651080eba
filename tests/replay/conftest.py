"""Recorded sessions for the replay tests: the learner's state machine and the sorting env play a
protocol with a scripted participant, and every message goes into a real database (``db_url``:
a SQLite file, a PostgreSQL database) as the recorder stores it (topic + JSON payload)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from services.common.messages import (
    Advice,
    AdviceRequest,
    Certainty,
    Episode,
    FaceAUs,
    Message,
    State,
    Transition,
)
from services.learner.config import variant_config
from services.learner.session import LearnerSession, SessionRules
from services.protocols import Protocol, load_protocol
from services.replay.replay import episode_objects, sorting_env
from storage import repo
from storage.db import init_db, session_factory

Advisor = Callable[[State, AdviceRequest, np.random.Generator], tuple[int, float]]


def colour_prior(protocol: Protocol, p_prior: float = 1.0) -> Advisor:
    """Ex.1's participant: structure advice right; the box labelled with the object's colour
    (with probability ``p_prior`` per object, else the correct box), wrong for half the objects.
    Response times around the paper's Ex.1A medians (1.81 s non-sorting, 1.60 s sorting)."""
    choice: dict[tuple[int, str], bool] = {}

    def advise(state: State, req: AdviceRequest, rng: np.random.Generator) -> tuple[int, float]:
        ids = dict(zip(req.option_names, req.options, strict=True))
        weight, pos = (state.state_name or "").split("/")
        if weight == "EMPTY":
            return (ids["GRASP" if pos == "AT-OBJECT" else "GO-TO-OBJECT"],
                    float(rng.lognormal(np.log(1810.0), 0.25)))
        assert state.object_id is not None
        obj = protocol.object(state.object_id)
        key = (state.episode, state.object_id)
        prior = choice.setdefault(key, bool(rng.random() < p_prior))
        box = _prior_box(protocol, obj) if prior else protocol.correct_box_for(obj.id)
        want = "DROP" if pos == f"AT-BOX-{box}" else f"GO-TO-BOX-{box}"
        return ids[want], float(rng.lognormal(np.log(1600.0), 0.25))

    return advise


def _prior_box(protocol: Protocol, obj: Any) -> int:
    """Ex.1: the box with the object's colour; Ex.2: feathers light, full of stones heavy, any
    other filling medium (never correct: the uncertain, wrong advice on unknown objects)."""
    for b in protocol.boxes:
        if b.colour == obj.colour:
            return b.id
    label = ("light" if "feathers" in obj.filling and "stones" not in obj.filling
             else "heavy" if obj.filling == "stones (full)" else "medium")
    return next(b.id for b in protocol.boxes if b.label == label)


def _dump(msg: Message) -> dict[str, Any]:
    return msg.model_dump(mode="json", by_alias=True)


def play_session(protocol: Protocol, session_id: str, advisor: Advisor, *, seed: int = 0,
                 variant: str = "lunaa-cr", certainty: bool = True, faces: bool = False,
                 stop_after: int | None = None,
                 objects: list[str] | None = None) -> list[tuple[str, dict[str, Any]]]:
    """Every message one session produces: state, advice_request, advice, certainty (optional,
    b_i from rt as cue_fusion would), face_aus (optional), action, transition, episode.
    ``objects`` overrides the protocol's object order (a lab that shuffles it)."""
    env = sorting_env(protocol)
    rng = np.random.default_rng(seed)
    rules = SessionRules(advice_episodes=protocol.advice.episodes)
    learner = LearnerSession(session_id, variant_config(variant,
                                                        reject_advice=protocol.may_reject_advice),
                             rules, seed=seed, expect_certainty=False)
    out: list[tuple[str, dict[str, Any]]] = []
    clock = [1_700_000_000_000.0]

    def emit(msg: Message) -> None:
        out.append((msg.topic.value, _dump(msg)))

    for e, obj in enumerate(episode_objects(protocol, recorded=objects or ())):
        if stop_after is not None and e >= stop_after:
            break
        s, info = env.reset(options={"object": obj})
        ret, done, step = 0.0, False, 0
        while not done:
            actions = [int(a) for a in np.flatnonzero(env.tables.valid[s])]
            state = State(session_id=session_id, episode=e, step=step, state_id=s,
                          actions=actions, action_names=[env.action_names[a] for a in actions],
                          state_name=env.state_names[s], object_id=obj.name)
            emit(state)
            replies = learner.handle(state, clock[0])
            if isinstance(replies[0], AdviceRequest):
                req = replies[0]
                emit(req)
                a_h, rt = advisor(state, req, rng)
                shown = clock[0]
                clock[0] += rt
                if faces:
                    for k in range(int(rt // 100)):
                        emit(FaceAUs(session_id=session_id, frame=k, capture_ms=shown + 100 * k,
                                     confidence=0.95, success=True,
                                     intensities={"AU01": float(rng.random()),
                                                  "AU04": float(rng.random() * 2)}))
                adv = Advice(session_id=session_id, request_id=req.request_id, action=a_h,
                             response_time_ms=rt, options_shown_at_ms=shown)
                emit(adv)
                if certainty:
                    b = float(np.clip(1.0 - (rt - 1800.0) / 4500.0, 0.0, 1.0))
                    emit(Certainty(session_id=session_id, request_id=req.request_id, b_i=b,
                                   rt=b, pool="rt_only", response_time_ms=rt))
                replies = learner.handle(adv, clock[0])
            action = replies[0]
            emit(action)
            s2, r, terminated, truncated, info = env.step(action.action)
            tr = Transition(session_id=session_id, episode=e, step=step, state_id=s,
                            action=action.action, reward=float(r), next_state_id=s2,
                            done=terminated, truncated=truncated)
            emit(tr)
            learner.handle(tr, clock[0])
            ret += float(r)
            s, step, done = s2, step + 1, terminated or truncated
            clock[0] += 500.0
        emit(Episode(session_id=session_id, episode=e, return_=ret, steps=step,
                     feedback_shown=protocol.feedback_after_episode, success=ret > 0,
                     object_id=obj.name))
    return out


def record(db: Session, messages: list[tuple[str, dict[str, Any]]], session_id: str) -> None:
    """Append the messages as the recorder does: (topic, payload, mono_ns, wall_ms)."""
    now = time.time() * 1000.0
    repo.append_events(db, session_id=session_id, events=[
        (topic, payload, time.monotonic_ns(), now + i) for i, (topic, payload) in
        enumerate(messages)])


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = init_db(db_url)
    yield eng
    eng.dispose()


def make_study(engine: Engine, protocol_name: str, n: int, *, p_prior: float = 1.0,
               seed: int = 0, kind: str = "real", **play: Any) -> list[str]:
    """n recorded sessions of one protocol, one participant each (P01, P02, ...), of ``kind``
    real or simulated."""
    protocol = load_protocol(protocol_name)
    ids = []
    with session_factory(engine)() as db:
        for i in range(n):
            code = f"P{len(repo.list_participants(db)) + 1:02d}"
            p = repo.create_participant(db, code=code, kind=kind)
            sess = repo.create_session(db, participant_id=p.id, protocol=protocol_name,
                                       variant=protocol.default_variant, seed=seed + i)
            msgs = play_session(protocol, sess.id, colour_prior(protocol, p_prior),
                                seed=seed + i, **play)
            record(db, msgs, sess.id)
            repo.set_status(db, session_id=sess.id, status="finished")
            ids.append(sess.id)
    return ids
