"""Fuzz every topic's payload on the bus against the real learner, robot_sim, cue_fusion and
the study server's recorder.

The three nodes run on threads of this process (their ``main``), the recorder
(``storage.recorder.Recorder``, which takes every topic) on a real SQLite file that holds the
fuzzed session, all on a real Zenoh router on loopback. Hypothesis (derandomized) makes payloads
from a valid example of each topic's model (``services.common.messages.TOPIC_MODELS``): a field
given another value of its own kind (any size of int, NaN and Infinity, long and huge strings),
a field of another type, a field missing, deep nesting, a wrong ``schema_version``, another
session's id, a bad key, and bytes that are not JSON at all. Each payload is followed on the
same publisher by a sentinel (bytes that are not JSON), so a service has handled the payload
once it has counted the sentinel's reject (``not_json``, or ``bad_key`` on a bad key): no sleeps.

Pass means, for every payload and every service that takes its topic: its thread is alive, it
counted no ``handler_error`` (an exception in a handler: the safety net caught a bug), and a
payload that ``decode`` refuses grew its reject counter by the reason ``decode`` gives. After
the fuzzing a valid Ex.1A session (start, a few advised steps) still runs on the same nodes,
and every event the recorder stored of the fuzzed session is a valid message (no NaN).
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.common import bus
from services.common.keys import (
    Topic,
    build_ack_key,
    build_key,
    liveliness_wildcard,
    new_session_id,
)
from services.common.messages import (
    CAMERA_HEADER,
    TOPIC_MODELS,
    DecodeError,
    DecodeReason,
    decode_sample,
)
from services.common.polling import wait_until
from services.common.settings import load_settings
from storage import repo
from storage.db import init_db, session_factory
from storage.recorder import Recorder

from .conftest import Lab

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Payloads per topic; 12 topics: the test takes about a minute on a loaded 2-core box.
MAX_EXAMPLES = 50
FUZZ_SESSION = "fuzz-1"
SENTINEL = b"\xffnot json"
#: Largest string a payload gets (a megabyte: well within Zenoh's message size).
HUGE = 1_000_000

#: A valid example of every topic's payload, beside the fields every message has.
BASES: dict[Topic, list[dict[str, Any]]] = {
    Topic.CONTROL: [{"command": "pause", "station": None, "learner": None},
                    {"command": "start", "protocol": "no-such-protocol", "seed": 1, "run": 0}],
    Topic.STATE: [{"episode": 0, "step": 0, "state_id": 0, "actions": [0, 1],
                   "action_names": ["A", "B"], "state_name": "S", "object_id": "o"}],
    Topic.ADVICE_REQUEST: [{"request_id": "r1", "state_id": 0, "options": [0, 1],
                            "option_names": ["A", "B"], "episode": 0, "step": 0,
                            "timeout_ms": 1000.0}],
    Topic.ADVICE: [{"request_id": "r1", "action": 0, "response_time_ms": 1200.0,
                    "options_shown_at_ms": 1.0, "advisor": "tablet"}],
    Topic.FACE_AUS: [{"frame": 1, "capture_ms": 1.0, "confidence": 0.9, "success": True,
                      "intensities": {"AU01": 0.5, "AU12": 1.0}}],
    Topic.CERTAINTY: [{"request_id": "r1", "b_i": 0.5, "rt": 0.5, "pool": "rt_only",
                       "response_time_ms": 100.0, "n_face_frames": 0}],
    Topic.ACTION: [{"request_id": "r1", "episode": 0, "step": 0, "state_id": 0, "action": 1,
                    "source": "policy", "t_q": 0.1, "advised_action": 0, "rejected": True}],
    Topic.TRANSITION: [{"episode": 0, "step": 0, "state_id": 0, "action": 0, "reward": -1.0,
                        "next_state_id": 1, "done": False, "request_id": "r1"}],
    Topic.EPISODE: [{"episode": 0, "return": -3.0, "steps": 3, "feedback_shown": True}],
    Topic.TRUST: [{"episode": 0, "trust": [0.5, None], "advised_actions": [1, None]}],
    Topic.CAMERA: [{"episode": 0, "step": 0, "width": 2, "height": 2, "encoding": "png"}],
    Topic.TABLES: [{"episode": 0, "q": [[0.0, 1.0]], "h": [[0.0, 0.0]], "trust": [None]}],
    Topic.ACK: [{"producer": "learner.x.00000000", "seqs": [1, 2]}],
    Topic.HOLD: [{"service": "robot_sim", "instance": "default", "reason": "no_recorder",
                  "since_ms": 1.0, "until_ms": 2.0}],
}

#: Which of the services takes which topic (the others skip it, or never get it).
_TAKERS: dict[Topic, tuple[str, ...]] = {
    Topic.CONTROL: ("learner", "robot_sim", "cue_fusion"),
    Topic.STATE: ("learner",),
    Topic.ADVICE: ("learner", "cue_fusion"),
    Topic.CERTAINTY: ("learner",),
    Topic.TRANSITION: ("learner",),
    Topic.ACTION: ("robot_sim",),
    Topic.ADVICE_REQUEST: ("cue_fusion",),
    Topic.FACE_AUS: ("cue_fusion",),
    # the learner's outbox, on its own key (lunaa/v1/<session>/ack/<producer>): no other
    # producer hears it, and the recorder's lunaa/v1/*/* does not match it
    Topic.ACK: ("learner",),
}
TAKERS = {t: (*_TAKERS.get(t, ()), *(("recorder",) if t is not Topic.ACK else ())) for t in Topic}


def message(topic: Topic, base: dict[str, Any], session_id: str = FUZZ_SESSION) -> dict[str, Any]:
    return {"schema_version": 1, "session_id": session_id, "timestamp_ms": 1.0e12, **base}


# --- payload strategies ----------------------------------------------------------------------
_leaf = (st.none() | st.booleans() | st.integers() | st.floats()
         | st.text(max_size=16))
_json = st.recursive(_leaf, lambda c: st.lists(c, max_size=4)
                     | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=8)
_big_ints = st.sampled_from([2**63 - 1, 2**63, 2**64, -(2**63) - 1, 10**8, 10**30, -1])
_odd_floats = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324])
_huge_text = st.integers(min_value=10_000, max_value=HUGE).map(lambda n: "x" * n)


def like(value: Any) -> st.SearchStrategy[Any]:
    """Another value of the same JSON kind as ``value`` (valid-shaped, maybe out of range)."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        return st.integers() | _big_ints
    if isinstance(value, float):
        return st.floats() | _odd_floats
    if isinstance(value, str):
        return st.text(max_size=64) | st.sampled_from(["", "ex1a", "../../dev/zero", "/dev/zero"]) \
            | _huge_text
    if isinstance(value, list):
        inner = like(value[0]) if value else _json
        return st.lists(inner, max_size=6) | st.lists(inner, min_size=2000, max_size=3000)
    if isinstance(value, dict):
        inner = like(next(iter(value.values()))) if value else _json
        return st.dictionaries(st.text(max_size=6), inner, max_size=4)
    return _json


@dataclass(frozen=True)
class Case:
    key: str
    raw: bytes
    what: str
    kind: str = ""

    def __repr__(self) -> str:  # hypothesis prints it: keep a megabyte out of the report
        body = self.raw if len(self.raw) < 300 else self.raw[:300] + b"..."
        return f"Case({self.what}, key={self.key!r}, {len(self.raw)} bytes: {body!r})"


KINDS = ("like", "wrong_type", "missing", "version", "extra", "nest", "session", "bad_key",
         "not_json", "not_object", "valid")


def _dump(payload: Any) -> bytes:
    return json.dumps(payload, allow_nan=True).encode()  # NaN / Infinity as JSON5-ish tokens


@st.composite
def cases(draw: st.DrawFn, topic: Topic, key: str) -> Case:
    case = draw(json_cases(topic, key))
    if topic != Topic.CAMERA or case.kind in ("not_json", "not_object"):
        return case  # a JSON object on camera is the old format 1: refused as camera_format
    # camera format 2: the fuzzed JSON as the header of a binary payload, an image after it
    image = draw(st.sampled_from([b"", b"\xff\xd8\xff\xe0" + bytes(range(256))]))
    return Case(case.key, CAMERA_HEADER.pack(len(case.raw)) + case.raw + image, case.what,
                case.kind)


@st.composite
def json_cases(draw: st.DrawFn, topic: Topic, key: str) -> Case:
    """Cases on ``key`` (the fuzzed session's key of ``topic``)."""
    base = message(topic, draw(st.sampled_from(BASES[topic])))
    kind = draw(st.sampled_from(KINDS))
    name = draw(st.sampled_from(sorted(base)))
    payload = dict(base)
    if kind == "like":
        for n in draw(st.lists(st.sampled_from(sorted(base)), min_size=1, max_size=3,
                               unique=True)):
            payload[n] = draw(like(base[n]))
    elif kind == "wrong_type":
        payload[name] = draw(_json)
    elif kind == "missing":
        del payload[name]
    elif kind == "version":
        payload["schema_version"] = draw(st.sampled_from([0, 2, "1", True, None, 1.5, 2**70,
                                                          [1]]))
        if draw(st.booleans()):
            del payload["schema_version"]
    elif kind == "extra":
        payload[draw(st.text(min_size=1, max_size=8))] = draw(_json)
    elif kind == "nest":
        depth = draw(st.sampled_from([50, 500, 20_000]))
        raw = _dump({**payload, name: "@@"}).replace(b'"@@"', b"[" * depth + b"]" * depth)
        return Case(key, raw, f"{name} nested {depth} deep", kind)
    elif kind == "session":
        payload["session_id"] = draw(st.sampled_from(["other-1", "", "a/b", "services",
                                                      "x" * 129, 7]))
    elif kind == "bad_key":
        chunk = draw(st.sampled_from(["services", "x" * 129, "bad:id", "caf%C3%A9x",
                                      "\u00e9t\u00e9"]))
        return Case(key.replace(f"/{FUZZ_SESSION}/", f"/{chunk}/", 1), _dump(payload),
                    f"bad key {chunk[:20]}", kind)
    elif kind == "not_json":
        raw = draw(st.binary(max_size=64) | st.just(b"") | st.just(b'{"session_id": ')
                   | st.just(b"\xc3\x28{}"))
        return Case(key, raw, "not json", kind)
    elif kind == "not_object":
        return Case(key, _dump(draw(st.lists(_json, max_size=3) | _leaf)), "not an object",
                    kind)
    return Case(key, _dump(payload), kind, kind)


# --- the nodes ---------------------------------------------------------------------------------
@dataclass
class Nodes:
    nodes: dict[str, Any] = field(default_factory=dict)
    threads: dict[str, threading.Thread] = field(default_factory=dict)
    ready: threading.Condition = field(default_factory=threading.Condition)
    factory: Any = None

    def on_ready(self, name: str) -> Callable[[Any], None]:
        def ready(node: Any) -> None:
            with self.ready:
                self.nodes[name] = node
                self.ready.notify_all()
        return ready

    def counts(self) -> dict[str, Counter[str]]:
        return {n: Counter(node.rejects.counts) for n, node in self.nodes.items()}

    def check_alive(self, what: str) -> None:
        for name, t in self.threads.items():
            assert t.is_alive(), f"{name} died after {what}"
            errors = self.nodes[name].rejects["handler_error"]  # the recorder: "invalid"
            assert errors == 0, f"{name} raised in a handler ({errors}x) after {what}"


@pytest.fixture
def nodes(lab: Lab, router: zenoh.Session, tmp_path: Path) -> Iterator[Nodes]:
    from services.cue_fusion import node as cue_fusion
    from services.learner import node as learner
    from services.robot_sim import node as robot_sim

    settings = load_settings(connect=[lab.endpoint], mode="peer",
                             robot_sim={"sim": "logic", "action_pace_s": 0})
    stop = threading.Event()
    out = Nodes()
    for name, mod in (("learner", learner), ("robot_sim", robot_sim),
                      ("cue_fusion", cue_fusion)):
        out.threads[name] = threading.Thread(target=mod.main,
                                             args=(settings, stop, out.on_ready(name)),
                                             daemon=True, name=f"fuzz-{name}")
        out.threads[name].start()
    with out.ready:
        assert out.ready.wait_for(lambda: len(out.nodes) == 3, 30), "nodes did not start"
    engine = init_db(f"sqlite:///{tmp_path / 'fuzz.db'}")
    factory = session_factory(engine)
    with factory() as db:
        p = repo.create_participant(db, code="FUZZ")
        repo.create_session(db, participant_id=p.id, protocol="ex1a", variant="lunaa-bcr",
                            session_id=FUZZ_SESSION)
    rz = bus.open_session(settings.zenoh)
    recorder = Recorder(rz, factory)
    out.nodes["recorder"] = recorder
    out.threads["recorder"] = recorder._writer
    out.factory = factory
    yield out
    recorder.close()
    rz.close()
    stop.set()
    for t in out.threads.values():
        t.join(10)
    engine.dispose()


def _expected(case: Case) -> Counter[str]:
    """The rejects ``decode`` says every taker of the topic must count (none if it decodes)."""
    try:
        decode_sample(case.key, case.raw)
    except DecodeError as err:
        return Counter({str(err.reason): 1})
    return Counter()


def test_every_topic_payload_fuzzed_on_the_bus(lab: Lab, router: zenoh.Session,
                                               nodes: Nodes) -> None:
    assert set(BASES) == set(TOPIC_MODELS), "a topic without a fuzz example"
    for topic, bases in BASES.items():
        for base in bases:  # the examples are valid: the fuzz starts from the model's shape
            TOPIC_MODELS[topic].model_validate(message(topic, base))
    z = lab.client()
    lab.wait_alive(z, "learner", "robot_sim", "cue_fusion")
    pubs: dict[str, zenoh.Publisher] = {}
    refused: Counter[str] = Counter()
    kinds: Counter[str] = Counter()
    by_takers: dict[str, Counter[str]] = {}

    def publisher(key: str) -> zenoh.Publisher:
        if key not in pubs:
            # the topic's priority, but reliable whatever its QoS: the sentinel must not be
            # dropped (and Zenoh's own publisher: bus.declare_publisher refuses bad keys)
            topic = Topic(key.split("/")[3])
            pubs[key] = z.declare_publisher(
                key, encoding=bus.JSON, priority=bus.TOPIC_QOS[topic].priority,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
            if TAKERS.get(topic):
                bus.wait_matched(z, key)
        return pubs[key]

    for topic in Topic:
        key = (build_ack_key(FUZZ_SESSION, nodes.nodes["learner"].pubs.producer)
               if topic is Topic.ACK else build_key(FUZZ_SESSION, topic))
        _fuzz_topic(topic, key, nodes, publisher, refused, kinds, by_takers)
    # the learner's tables queryable: garbage payloads, and keys that are no session key
    learner = nodes.nodes["learner"]
    bad_keys = learner.rejects["bad_key"]
    # (a session of no learner: a fuzzed start of ex1a may have made one of fuzz-1)
    for chunk in ("fuzz-none", "services", "x" * 129, "bad:id"):
        assert bus.query(z, f"lunaa/v1/{chunk}/tables", payload=b"\xff", timeout_s=5.0) == []
    wait_until(lambda: learner.rejects["bad_key"] >= bad_keys + 3, 20,
               "the learner to refuse three tables queries as bad_key")
    nodes.check_alive("the tables queries")
    # every kind of payload was sent, and refused for every reason decode has (but one)
    assert set(kinds) == set(KINDS) and sum(kinds.values()) >= len(Topic) * MAX_EXAMPLES // 2, \
        kinds
    assert refused[DecodeReason.INVALID.value] > 50, refused
    # the recorder refused exactly what decode refuses: no exception behind its "invalid"
    recorder = nodes.nodes["recorder"]
    assert recorder.flush(20)
    assert recorder.rejects[DecodeReason.INVALID.value] == \
        by_takers["recorder"][DecodeReason.INVALID.value]
    with nodes.factory() as db:
        stored = repo.list_events(db, session_id=FUZZ_SESSION, limit=10_000)
    assert len(stored) > 20, len(stored)  # the valid-shaped payloads were recorded ...
    for e in stored:  # ... as the validated message
        payload = dict(e.payload)
        if e.topic == Topic.CAMERA.value:  # its header, and the image's length
            assert isinstance(payload.pop("data_len"), int)
        json.dumps(payload, allow_nan=False)
        TOPIC_MODELS[Topic(e.topic)].model_validate(payload)
    assert {r.value for r in DecodeReason} - {"unknown_topic"} <= set(refused), refused
    for p in pubs.values():
        p.undeclare()
    _a_valid_session_runs(lab, z, nodes)


def _fuzz_topic(topic: Topic, key: str, nodes: Nodes,
                publisher: Callable[[str], zenoh.Publisher], refused: Counter[str],
                kinds: Counter[str], by_takers: dict[str, Counter[str]]) -> None:
    takers = TAKERS.get(topic, ())

    @given(case=cases(topic, key))
    @settings(derandomize=True, max_examples=MAX_EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def fuzz(case: Case) -> None:
        expected = _expected(case)
        refused.update(expected)
        for name in takers:
            by_takers.setdefault(name, Counter()).update(expected)
        kinds[case.kind] += 1
        before = nodes.counts()
        pub = publisher(case.key)
        pub.put(case.raw)
        pub.put(SENTINEL)
        want = expected + _expected(Case(case.key, SENTINEL, "sentinel"))  # not_json or bad_key

        def handled(name: str) -> bool:
            got = nodes.counts()[name]
            return all(got[r] >= before[name][r] + n for r, n in want.items())

        for name in takers:
            wait_until(lambda name=name: handled(name), 20,
                       f"{name} to count the rejects {dict(want)} of {case!r}")
        nodes.check_alive(repr(case))

    fuzz()


def _a_valid_session_runs(lab: Lab, z: zenoh.Session, nodes: Nodes) -> None:
    """Ex.1A on the fuzzed nodes: started, the first advice answered, a few steps played."""
    sid = new_session_id("after-fuzz")
    rec = lab.recorder(z, sid)
    lab.advisor(z, sid, lambda _s, req: (req.options[0], 1500.0))
    bus.wait_matched(z, build_key(sid, Topic.CONTROL))
    lab.control(z, sid, "start", protocol="ex1a", seed=3)
    rec.wait(lambda r: len(r.of("transition")) >= 3 and r.of("certainty"), 60,
             "three transitions and a certainty of the session after the fuzzing")
    actions = rec.of("action")
    assert actions and all(a.session_id == sid for a in actions)
    assert any(a.source == "advice" for a in actions), actions
    lab.control(z, sid, "stop")
    nodes.check_alive("the valid session")
    assert bus.alive(z, liveliness_wildcard(), 2.0)
