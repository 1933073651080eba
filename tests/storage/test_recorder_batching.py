"""The recorder's group commit: events that come close together share one commit; what is
written ahead (the study server's advice, which the learner waits for) is committed at once."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import zenoh
from sqlalchemy.orm import Session, sessionmaker

from services.common import bus
from services.common.keys import build_key
from services.common.messages import Advice, State, encode
from services.common.outbox import stamp
from services.common.polling import wait_until
from services.common.settings import ZenohSettings
from storage import repo
from storage.models import StudySession
from storage.recorder import Recorder

pytestmark = pytest.mark.integration
WAIT = 10.0
LONG = 60.0
"""A linger far longer than any wait of these tests: a batch that waited for it fails them."""


@pytest.fixture
def zs(router: str) -> Iterator[zenoh.Session]:
    with bus.open_session(ZenohSettings(mode="client", connect=[router],
                                        multicast_scouting=False)) as s:
        yield s


def state(sid: str, step: int) -> State:
    return State(session_id=sid, episode=0, step=step, state_id=step % 5, actions=[0, 1])


def test_a_write_ahead_is_committed_at_once_with_what_waits(
        zs: zenoh.Session, factory: sessionmaker[Session],
        make_session: Callable[..., StudySession]) -> None:
    """Bus events wait for the linger (here a minute) to share a commit; an advice written
    ahead meanwhile is committed at once, and takes them along in the same commit."""
    sids = [make_session(code=f"P{i}").id for i in range(3)]
    rec = Recorder(zs, factory, linger_s=LONG)
    try:
        key = build_key(sids[0], "state")
        bus.wait_matched(zs, key)
        for k, sid in enumerate(sids):
            zs.put(build_key(sid, "state"), encode(state(sid, k)),
                   attachment=stamp("robot_sim.a.00000001", k + 1))
        wait_until(lambda: rec.received == 3, WAIT, "the three states heard")
        assert rec.stats["batches"] == 0  # lingering: nothing written ahead among them
        advice = Advice(session_id=sids[1], request_id="r0", action=1, response_time_ms=900.0)
        seq = rec.write_ahead(advice, "study_server.server.0000000b", 1).result(WAIT)
        assert rec.stats["batches"] == 1 and rec.stats["committed"] == 4
        with factory() as db:
            rows = repo.list_events(db, session_id=sids[1])
        assert [(r.topic, r.seq) for r in rows] == [("state", 1), ("advice", seq)]
        assert seq == 2
    finally:
        rec.close()


def test_without_a_write_ahead_the_batch_waits_no_longer_than_the_linger(
        zs: zenoh.Session, factory: sessionmaker[Session],
        make_session: Callable[..., StudySession]) -> None:
    """With the default linger (milliseconds) lone events are committed and acknowledged
    soon; with ``linger_s=0`` every event is its own batch when they come one by one."""
    sid = make_session().id
    for linger in (None, 0.0):
        rec = Recorder(zs, factory) if linger is None else Recorder(zs, factory,
                                                                     linger_s=linger)
        try:
            key = build_key(sid, "state")
            bus.wait_matched(zs, key)
            before = rec.stats["committed"]
            for k in range(3):
                zs.put(key, encode(state(sid, k)))
                wait_until(lambda r=rec, n=before + k + 1: r.stats["committed"] == n, WAIT,
                           "each state committed before the next is sent")
            assert rec.stats["batches"] == 3
        finally:
            rec.close()
