"""cue_fusion node over real Zenoh on loopback: certainty with and without face frames, rejects."""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_key, liveliness_wildcard
from services.common.messages import (
    Advice,
    AdviceRequest,
    Certainty,
    Control,
    FaceAUs,
    encode,
    now_ms,
)
from services.common.polling import wait_until
from services.common.settings import CueFusionSettings
from services.cue_fusion import node as cf
from services.cue_fusion import session as cs
from services.cue_fusion.fusion import CueThresholds, fuse
from tests.cue_fusion.harness import WAIT, Inbox, Running, client_settings, start_node

pytestmark = pytest.mark.integration
@pytest.fixture
def z(router: str) -> Iterator[zenoh.Session]:
    with bus.open_session(client_settings(router)) as s:
        yield s


def frames_in(run: Running, sid: str, n: int) -> None:
    """Wait until ``run``'s node has taken ``n`` face frames of session ``sid``."""
    def taken() -> bool:
        with run.node.lock:
            cue = run.node.sessions.get(sid)
            return cue is not None and cue.frames_seen >= n
    wait_until(taken, WAIT, f"{n} face frames of {sid} taken")


@pytest.fixture
def lop(router: str, z: zenoh.Session) -> Iterator[Running]:
    r = start_node(router, z, "t-lop", pool="lop")
    yield r
    r.stop.set()
    r.thread.join(WAIT)
    assert not r.thread.is_alive()


def thresholds(**kw: Any) -> CueThresholds:
    return cf.thresholds_from(CueFusionSettings(**kw))


def frame(sid: str, i: int, capture_ms: float, au01: float, success: bool = True,
          confidence: float = 0.95) -> FaceAUs:
    return FaceAUs(session_id=sid, frame=i, capture_ms=capture_ms, confidence=confidence,
                   success=success, intensities={"AU01": au01, "AU02": 1.0, "AU45": 3.0 * i})


def test_rt_only_without_face_frames(lop: Running, z: zenoh.Session) -> None:
    inbox = Inbox(z, Topic.CERTAINTY)
    for rt_ms in (1000.0, 3000.0):
        req = AdviceRequest(session_id="s-rt", request_id=f"r{int(rt_ms)}", state_id=0,
                            options=[0, 1])
        bus.send(z, req)
        bus.send(z, Advice(session_id="s-rt", request_id=req.request_id, action=1,
                           response_time_ms=rt_ms))
        c = inbox.get()
        assert isinstance(c, Certainty) and c.request_id == req.request_id
        expected = fuse(rt_ms, None, thresholds())
        assert c.pool == "rt_only" and c.f is None and c.n_face_frames == 0
        assert c.b_i == pytest.approx(expected.b_i) and c.rt == pytest.approx(expected.rt)
        assert c.response_time_ms == rt_ms
    # Eq. (4) with the default RT_min 1800 / RT_max 6300: 1000 ms is certain, 3000 ms is not.
    assert fuse(1000.0, None, thresholds()).b_i == 1.0
    assert fuse(3000.0, None, thresholds()).b_i == pytest.approx(1 - 1200 / 4500)


def _face_session(z: zenoh.Session, sid: str, shown: float, rt_ms: float) -> list[FaceAUs]:
    """Frames around one advice window: inside (a ramp), unusable ones, and ones outside."""
    frames = [frame(sid, 0, shown - 500, 4.0)]  # before the options were shown
    frames += [frame(sid, i, shown + 100 * i, 0.3 * i) for i in range(1, 9)]
    frames += [frame(sid, 20, shown + 150, 5.0, success=False),
               frame(sid, 21, shown + 250, 5.0, confidence=0.3)]
    frames += [frame(sid, 30, shown + rt_ms + 400, 0.0)]  # after the advice
    for f in frames:
        bus.send(z, f, reliable=True)
    return frames


def test_lop_and_iop_with_face_frames(router: str, z: zenoh.Session, lop: Running) -> None:
    iop = start_node(router, z, "t-iop", pool="iop")
    try:
        inbox = Inbox(z, Topic.CERTAINTY)
        rt_ms = 2000.0
        shown = time.time() * 1000.0 - 10_000
        sent = _face_session(z, "s-face", shown, rt_ms)
        for run in (lop, iop):  # frames are buffered before the advice arrives
            frames_in(run, "s-face", len(sent))
        bus.send(z, Advice(session_id="s-face", request_id="rf", action=0, response_time_ms=rt_ms,
                           options_shown_at_ms=shown))
        got = {}
        for _ in range(2):
            c = inbox.get()
            assert isinstance(c, Certainty)
            got[c.pool] = c
        assert set(got) == {"lop", "iop"}
        # The window holds frames 1..8 (usable, between shown and shown + rt): AU01 ramps 0.3 /
        # frame, AU02 constant, AU45 excluded: FB = 0.3, f = 1 - (0.3 - 0.1) / 0.4 = 0.5.
        window = [cs.au_frame(frame("s-face", i, shown + 100 * i, 0.3 * i)) for i in range(1, 9)]
        for pool, c in got.items():
            expected = fuse(rt_ms, window, thresholds(pool=pool))
            assert c.n_face_frames == 8
            assert c.f == pytest.approx(0.5) == pytest.approx(expected.f)
            assert c.b_i == pytest.approx(expected.b_i)
            assert c.rt == pytest.approx(expected.rt)
        assert got["lop"].b_i == pytest.approx(0.5 * (got["lop"].rt + 0.5))
        assert got["lop"].b_i != pytest.approx(got["iop"].b_i)
    finally:
        iop.stop.set()
        iop.thread.join(WAIT)


def test_request_timestamp_starts_the_window(lop: Running, z: zenoh.Session) -> None:
    inbox = Inbox(z, Topic.CERTAINTY)
    now = time.time() * 1000.0
    req = AdviceRequest(session_id="s-req", request_id="rq", state_id=3, options=[2, 3],
                        timestamp_ms=now - 1000.0)
    bus.send(z, req)
    for i in range(4):  # two frames before the request, two inside the window
        bus.send(z, frame("s-req", i, now - 1600 + 400 * i, float(i)), reliable=True)
    frames_in(lop, "s-req", 4)
    bus.send(z, Advice(session_id="s-req", request_id="rq", action=2, response_time_ms=1000.0,
                       timestamp_ms=now))
    c = inbox.get()
    assert isinstance(c, Certainty)
    assert c.n_face_frames == 2 and c.pool == "lop"


def test_waits_for_late_frames_of_a_live_stream(lop: Running, z: zenoh.Session) -> None:
    inbox = Inbox(z, Topic.CERTAINTY)
    shown = time.time() * 1000.0 - 1500
    for i in range(3):
        bus.send(z, frame("s-late", i, shown + 100 * i, 0.2 * i), reliable=True)
    frames_in(lop, "s-late", 3)
    bus.send(z, Advice(session_id="s-late", request_id="rl", action=0, response_time_ms=1000.0,
                       options_shown_at_ms=shown))
    bus.send(z, frame("s-late", 3, shown + 900, 0.6), reliable=True)  # captured before the advice
    bus.send(z, frame("s-late", 4, shown + 1100, 0.8), reliable=True)  # ends the window
    c = inbox.get()
    assert isinstance(c, Certainty) and c.n_face_frames == 4


def test_bad_input_is_rejected_and_node_lives_on(lop: Running, z: zenoh.Session) -> None:
    inbox = Inbox(z, Topic.CERTAINTY)
    rejects = lop.node.rejects
    key = build_key("s-bad", Topic.ADVICE)
    z.put(key, b"not json")
    z.put(key, b'{"schema_version": 2, "session_id": "s-bad", "request_id": "x", "action": 0,'
               b' "response_time_ms": 10}')
    z.put(key, b'{"schema_version": 1, "session_id": "s-bad", "request_id": "x", "action": -1,'
               b' "response_time_ms": 10}')
    z.put(build_key("s-bad", Topic.FACE_AUS), encode(frame("other", 0, 0.0, 1.0)))
    adv = Advice(session_id="s-bad", request_id="dup", action=0, response_time_ms=1500.0)
    bus.send(z, adv)
    assert isinstance(inbox.get(), Certainty)
    bus.send(z, adv)  # the same advice again: one certainty per request
    z.put(key, encode(Advice(session_id="s-bad", request_id="ok", action=0,
                             response_time_ms=4000.0)))
    c = inbox.get()
    assert isinstance(c, Certainty) and c.request_id == "ok"
    wait_until(lambda: rejects["duplicate_advice"] >= 1, WAIT, "the duplicate rejected")
    assert rejects["not_json"] == 1
    assert rejects["schema_version"] == 1
    assert rejects["invalid"] == 1
    assert rejects["session_mismatch"] == 1
    assert rejects["duplicate_advice"] == 1
    assert lop.thread.is_alive()


def test_stop_forgets_the_session(lop: Running, z: zenoh.Session) -> None:
    inbox = Inbox(z, Topic.CERTAINTY)
    bus.send(z, Advice(session_id="s-stop", request_id="a1", action=0, response_time_ms=10.0))
    assert isinstance(inbox.get(), Certainty)
    bus.send(z, Control(session_id="s-stop", command="stop"))
    wait_until(lambda: "s-stop" not in lop.node.sessions, WAIT, "the session forgotten")
    # After a stop the same request id is a new request, not a duplicate.
    bus.send(z, Advice(session_id="s-stop", request_id="a1", action=0, response_time_ms=10.0))
    assert isinstance(inbox.get(), Certainty)


def test_openface_tail_feeds_advising_sessions(router: str, z: zenoh.Session, synth: Any,
                                               tmp_path: Path) -> None:
    csv = tmp_path / "live.csv"
    node = start_node(router, z, "t-tail", openface_csv=csv)
    try:
        faces = Inbox(z, Topic.FACE_AUS)
        certs = Inbox(z, Topic.CERTAINTY)
        bus.send(z, AdviceRequest(session_id="s-of", request_id="of1", state_id=0,
                                  options=[0, 1]))

        def asking(sid: str) -> bool:  # the request is open before OpenFace writes
            with node.node.lock:  # the window and its gate are set under it, together
                cue = node.node.sessions.get(sid)
                return cue is not None and bool(cue.open)
        wait_until(lambda: asking("s-of"), WAIT, "the request open")
        rec = synth(seed=3).add(10, ramp=0.1).add(2, success=0).add(3, ramp=0.1)
        with csv.open("w") as fh:
            fh.write(rec.text())
        got: list[FaceAUs] = []
        while len(got) < len(rec.rows):
            m = faces.get()
            assert isinstance(m, FaceAUs) and m.session_id == "s-of"
            got.append(m)
        got.sort(key=lambda m: m.frame)
        assert [m.frame for m in got] == [r.frame for r in rec.rows]
        for m, r in zip(got, rec.rows, strict=True):  # OpenFace seconds -> epoch ms
            assert m.capture_ms - got[0].capture_ms == pytest.approx(1000 * r.timestamp)
            assert m.success == bool(r.success)
        assert "AU01" in got[0].intensities and "AU01_r" not in got[0].intensities
        shown = got[0].capture_ms - 1
        rt_ms = got[-1].capture_ms - shown + 1
        bus.send(z, Advice(session_id="s-of", request_id="of1", action=1, response_time_ms=rt_ms,
                           options_shown_at_ms=shown))
        c = certs.get()
        assert isinstance(c, Certainty)
        expected = fuse(rt_ms, [cs.au_frame(m) for m in got], thresholds())
        assert c.n_face_frames == 13 == expected.n_frames  # the two failed frames are ignored
        assert c.pool == "lop" and c.b_i == pytest.approx(expected.b_i)
        # No session is advising any more after the tail's grace: new rows go nowhere.
        wait_until(lambda: not node.node.sessions_for_frame(got[-1].capture_ms, time.time() * 1e3),
                   cs.ADVISING_TAIL_MS / 1000 + WAIT, "the advice window closed")
        with csv.open("a") as fh:
            fh.write(rec.line(rec.rows[-1]))
        # Then a request of another session whose window starts 500 s later, and a row captured
        # 1000 s later, which it wants (the row before it is outside that window). Rows are
        # read and sent in order: once that row's frame is in, the row before went nowhere.
        later = dataclasses.replace(rec.rows[-1], timestamp=rec.rows[-1].timestamp + 1000.0)
        bus.send(z, AdviceRequest(session_id="s-of2", request_id="of2", state_id=0,
                                  options=[0, 1], timestamp_ms=got[-1].capture_ms + 500_000))
        wait_until(lambda: asking("s-of2"), WAIT, "the second request open")
        with csv.open("a") as fh:
            fh.write(rec.line(later))
        m = faces.get()
        assert isinstance(m, FaceAUs) and m.session_id == "s-of2", m
        assert m.capture_ms == pytest.approx(got[-1].capture_ms + 1_000_000, abs=1)
    finally:
        node.stop.set()
        node.thread.join(WAIT)
    assert not node.thread.is_alive()


def test_face_rows_go_only_to_the_session_being_asked_and_are_consumed_once(
        router: str, z: zenoh.Session, synth: Any, tmp_path: Path) -> None:
    csv = tmp_path / "booth.csv"
    node = start_node(router, z, "t-gate", openface_csv=csv)
    try:
        faces = Inbox(z, Topic.FACE_AUS)
        certs = Inbox(z, Topic.CERTAINTY)
        # s-asked has an open request; s-done's advice came long ago; s-idle never asked.
        bus.send(z, AdviceRequest(session_id="s-done", request_id="d1", state_id=0,
                                  options=[0, 1], timestamp_ms=now_ms() - 60_000))
        bus.send(z, Advice(session_id="s-done", request_id="d1", action=0,
                           response_time_ms=900.0, timestamp_ms=now_ms() - 59_000))
        assert certs.get().session_id == "s-done"  # type: ignore[attr-defined]
        bus.send(z, Control(session_id="s-idle", command="start", protocol="ex1a"))
        bus.send(z, AdviceRequest(session_id="s-asked", request_id="a1", state_id=0,
                                  options=[0, 1], timeout_ms=600_000.0))
        wait_until(lambda: "s-asked" in node.node.sessions_for_frame(now_ms(), now_ms()),
                   what="the request's window open")
        rec = synth(seed=4).add(12, ramp=0.1)
        csv.write_text(rec.text())
        got = [faces.get() for _ in rec.rows]
        assert {m.session_id for m in got} == {"s-asked"}  # type: ignore[attr-defined]
        shown = min(m.capture_ms for m in got) - 1  # type: ignore[attr-defined]
        last = max(m.capture_ms for m in got)  # type: ignore[attr-defined]
        bus.send(z, Advice(session_id="s-asked", request_id="a1", action=1,
                           response_time_ms=last - shown, options_shown_at_ms=shown))
        c = certs.get()
        assert isinstance(c, Certainty) and c.n_face_frames == len(rec.rows)
        with node.node.lock:  # each row handled once: the node does not hear its own rows
            assert node.node.sessions["s-asked"].frames_seen == len(rec.rows)
        assert "s-done" not in node.node.sessions or not \
            node.node.sessions["s-done"].frames_seen
        # A stop drops the session and its window.
        bus.send(z, Control(session_id="s-asked", command="stop"))
        wait_until(lambda: "s-asked" not in node.node.sessions, what="session dropped")
        assert node.node.sessions_for_frame(last, now_ms()) == []
    finally:
        node.stop.set()
        node.thread.join(WAIT)
    assert not node.thread.is_alive()


def test_feeder_anchor_resets_when_openface_restarts(tmp_path: Path) -> None:
    from services.cue_fusion.fusion import AUFrame

    f = cf.OpenFaceFeeder(tmp_path / "x.csv", anchor_ms=1_000_000.0)
    assert f.capture_ms(AUFrame(2.0, 60, 0.9, True), read_at_ms=5e6) == 1_000_000.0
    assert f.capture_ms(AUFrame(2.5, 75, 0.9, True), read_at_ms=5e6) == 1_000_500.0
    assert f.capture_ms(AUFrame(0.0, 1, 0.9, True), read_at_ms=7e6) == 7e6  # timestamps restart
    f.tail.close()


def test_service_subprocess_answers_and_exits_on_sigterm(router: str, z: zenoh.Session,
                                                         tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    log_path = tmp_path / "cue_fusion.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "service", "cue_fusion", "--mode", "client",
             "--connect", router, "--pool", "iop"], cwd=root, stdout=log,
            stderr=subprocess.STDOUT, env={**os.environ, "LUNAA__INSTANCE": "t-proc",
                                           "LUNAA__CUE_FUSION__RT_MAX_MS": "3270",
                                           "LUNAA__CUE_FUSION__RT_MIN_MS": "1270"})
    token = "lunaa/v1/services/cue_fusion/t-proc"
    try:
        deadline = time.monotonic() + 30
        while token not in bus.alive(z, liveliness_wildcard("cue_fusion"), 1.0):
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, "no token"
        inbox = Inbox(z, Topic.CERTAINTY)
        bus.send(z, Advice(session_id="s-proc", request_id="p1", action=0,
                           response_time_ms=2270.0))
        c = inbox.get()
        assert isinstance(c, Certainty)
        # RT_min / RT_max from the environment: rt = 1 - (2270 - 1270) / (3270 - 1270) = 0.5.
        assert c.rt == pytest.approx(0.5) and c.pool == "rt_only"
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(20)
    assert rc == 0, log_path.read_text()
    # built, before its first message: its start-up objects left the cyclic collector
    assert re.search(r"cue_fusion INFO \d{4,} start-up objects frozen \(gc.freeze\)",
                     log_path.read_text()), log_path.read_text()
    deadline = time.monotonic() + WAIT
    while token in bus.alive(z, liveliness_wildcard("cue_fusion"), 1.0):
        assert time.monotonic() < deadline, "token still alive after exit"
