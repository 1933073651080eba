"""Every payload model encodes and decodes; bad payloads raise DecodeError with a reason."""

import json
import math
import typing

import pytest
from pydantic import ValidationError

from services.common import bus
from services.common import messages as m
from services.common.keys import Topic
from services.common.messages import DecodeError, DecodeReason

S = "sess-1"

EXAMPLES: dict[Topic, m.Message] = {
    Topic.CONTROL: m.Control(session_id=S, command="start", protocol="ex1a", variant="lunaa-cr",
                             seed=3),
    Topic.STATE: m.State(session_id=S, episode=2, step=1, state_id=4, actions=[0, 1, 2],
                         action_names=["GO-TO-OBJECT", "GRASP", "DROP"], object_id="o1"),
    Topic.ADVICE_REQUEST: m.AdviceRequest(session_id=S, request_id="r1", state_id=4,
                                          options=[0, 3], timeout_ms=10000),
    Topic.ADVICE: m.Advice(session_id=S, request_id="r1", action=3, response_time_ms=1810.5),
    Topic.FACE_AUS: m.FaceAUs(session_id=S, frame=12, capture_ms=1.7e12, confidence=0.97,
                              success=True, intensities={"AU01": 0.3, "AU45": 1.2}),
    Topic.CERTAINTY: m.Certainty(session_id=S, request_id="r1", b_i=0.8, rt=0.83, f=0.7,
                                 pool="lop", response_time_ms=2560.0, n_face_frames=70),
    Topic.ACTION: m.Action(session_id=S, request_id="r1", state_id=4, action=2, source="policy",
                           advised_action=3, rejected=True, t_h=0.2, t_q=0.4, p_reject=0.6),
    Topic.TRANSITION: m.Transition(session_id=S, episode=2, step=3, state_id=4, action=2,
                                   reward=-10, next_state_id=0, done=True),
    Topic.EPISODE: m.Episode(session_id=S, episode=2, return_=10.0, feedback_shown=True),
    Topic.TRUST: m.Trust(session_id=S, episode=2, trust=[0.5, None, 0.1], t_q=0.1),
    Topic.CAMERA: m.CameraFrame(session_id=S, episode=0, step=1, width=4, height=3,
                                image=b"\x89PNG\r\n\x1a\n"),
    Topic.TABLES: m.TablesReply(session_id=S, episode=1, q=[[0.0, 1.0], [2.0, 3.0]],
                                h=[[0.0, 0.1], [0.0, 0.0]], trust=[None, 0.4]),
    Topic.ACK: m.Ack(session_id=S, producer="robot_sim.default.0a1b2c3d", seqs=[3, 1, 2]),
    Topic.HOLD: m.Hold(session_id=S, service="robot_sim", instance="default",
                       reason="no_recorder", since_ms=1.7e12, until_ms=1.7e12 + 5000),
}


def test_every_topic_has_a_model_and_an_example():
    assert set(m.TOPIC_MODELS) == set(Topic) == set(EXAMPLES)


@pytest.mark.parametrize("topic", list(Topic))
def test_round_trip(topic):
    msg = EXAMPLES[topic]
    assert type(msg) is m.TOPIC_MODELS[topic] and msg.topic == topic
    raw = m.encode(msg)
    data = fields_of(topic, raw)
    assert data["schema_version"] == 1 and data["session_id"] == S
    assert m.decode(topic, raw) == msg
    key = bus.message_key(msg)
    assert key == f"lunaa/v1/{S}/{topic.value}" + (f"/{msg.producer}" if topic == "ack" else "")
    assert m.decode_sample(key, raw) == ((S, topic), msg)


def test_episode_return_is_spelt_return_on_the_wire():
    data = json.loads(m.encode(EXAMPLES[Topic.EPISODE]))
    assert data["return"] == 10.0 and "return_" not in data


def test_extra_fields_are_ignored():
    data = json.loads(m.encode(EXAMPLES[Topic.ADVICE]))
    data["future_field"] = [1, 2]
    assert m.decode("advice", json.dumps(data).encode()) == EXAMPLES[Topic.ADVICE]


def fields_of(topic: Topic, raw: bytes) -> dict:
    """The JSON fields of a payload (a camera frame's: its header)."""
    return json.loads(bytes(m.split_camera(raw)[0]) if topic == Topic.CAMERA else raw)


def wire(topic: Topic, data: dict, image: bytes = b"") -> bytes:
    """A payload of ``topic`` with these JSON fields (a camera frame: as its header)."""
    text = json.dumps(data).encode()
    return m.CAMERA_HEADER.pack(len(text)) + text + image if topic == Topic.CAMERA else text


def _payload(topic: Topic, **changes) -> bytes:
    data = fields_of(topic, m.encode(EXAMPLES[topic]))
    for k, v in changes.items():
        if v is ...:
            data.pop(k)
        else:
            data[k] = v
    return wire(topic, data)


@pytest.mark.parametrize(
    ("topic", "payload", "reason", "text"),
    [
        ("advice", b"\xff\xfe not json", DecodeReason.NOT_JSON, "Invalid JSON"),
        ("advice", b"[1, 2]", DecodeReason.NOT_OBJECT, "not a JSON object"),
        ("advice", b"42", DecodeReason.NOT_OBJECT, "not a JSON object"),
        ("advice", _payload(Topic.ADVICE, schema_version=2), DecodeReason.SCHEMA_VERSION,
         "schema_version 2"),
        ("advice", _payload(Topic.ADVICE, schema_version=...), DecodeReason.SCHEMA_VERSION,
         "missing"),
        ("advice", _payload(Topic.ADVICE, schema_version=True), DecodeReason.SCHEMA_VERSION,
         "integer"),
        ("weather", m.encode(EXAMPLES[Topic.ADVICE]), DecodeReason.UNKNOWN_TOPIC, "weather"),
        ("advice", _payload(Topic.ADVICE, action=-1, response_time_ms="slow"),
         DecodeReason.INVALID, "action: Input should be greater than or equal to 0"),
        ("advice", _payload(Topic.ADVICE, request_id=...), DecodeReason.INVALID,
         "request_id: Field required"),
        ("advice", _payload(Topic.ADVICE, session_id="a/b"), DecodeReason.INVALID, "session_id"),
        ("control", _payload(Topic.CONTROL, protocol=None), DecodeReason.INVALID,
         "needs a protocol"),
        ("action", _payload(Topic.ACTION, source="advice"), DecodeReason.INVALID,
         "action == advised_action"),
        ("state", _payload(Topic.STATE, action_names=["A"]), DecodeReason.INVALID,
         "action_names has 1 entries"),
        ("face_aus", _payload(Topic.FACE_AUS, intensities={"AU1_r": 1.0}), DecodeReason.INVALID,
         "intensities"),
        ("tables", _payload(Topic.TABLES, trust=[0.1]), DecodeReason.INVALID, "states"),
    ],
)
def test_decode_errors_have_reasons(topic, payload, reason, text):
    with pytest.raises(DecodeError) as info:
        m.decode(topic, payload)
    assert info.value.reason == reason
    assert text in str(info.value)


def test_session_mismatch_and_bad_key():
    raw = m.encode(EXAMPLES[Topic.ADVICE])
    with pytest.raises(DecodeError) as info:
        m.decode_sample("lunaa/v1/other/advice", raw)
    assert info.value.reason == DecodeReason.SESSION_MISMATCH
    with pytest.raises(DecodeError) as info:
        m.decode_sample("lunaa/v1/a/b/advice", raw)
    assert info.value.reason == DecodeReason.BAD_KEY


def test_decode_accepts_bytearray_memoryview_and_str():
    raw = m.encode(EXAMPLES[Topic.STATE])
    for p in (bytearray(raw), memoryview(raw), raw.decode()):
        assert m.decode("state", p) == EXAMPLES[Topic.STATE]


def test_many_errors_are_summarised():
    with pytest.raises(DecodeError, match="and [0-9]+ more") as info:
        m.decode("transition", b'{"schema_version": 1, "session_id": "s"}')
    assert info.value.reason == DecodeReason.INVALID


def test_models_are_frozen_and_validate_in_code():
    msg = EXAMPLES[Topic.ADVICE]
    with pytest.raises(ValidationError):
        msg.action = 1  # type: ignore[misc]
    with pytest.raises(ValidationError):
        m.Advice(session_id="x*", request_id="r", action=0, response_time_ms=1)


def _has_float(tp: object) -> bool:
    return tp is float or any(_has_float(a) for a in typing.get_args(tp))


def _first_leaf(value: object, new: float) -> object:
    """``value`` with its first number (in a list or dict, however nested) replaced by ``new``."""
    if isinstance(value, list) and value:
        return [_first_leaf(value[0], new), *value[1:]]
    if isinstance(value, dict) and value:
        k = next(iter(value))
        return {**value, k: _first_leaf(value[k], new)}
    return new


FLOAT_FIELDS = [(topic, name) for topic, model in m.TOPIC_MODELS.items()
                for name, f in model.model_fields.items() if _has_float(f.annotation)]


@pytest.mark.parametrize(("topic", "field"), FLOAT_FIELDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_infinity_are_refused_in_every_float(topic, field, bad):
    data = fields_of(topic, m.encode(EXAMPLES[topic]))
    key = m.TOPIC_MODELS[topic].model_fields[field].alias or field
    good = dict(data, **{key: _first_leaf(data.get(key), 0.5)})
    m.decode(topic, wire(topic, good))  # the field takes a finite number here
    data[key] = _first_leaf(data.get(key), bad)
    with pytest.raises(DecodeError) as info:
        m.decode(topic, wire(topic, data))  # json writes NaN / Infinity literals
    assert info.value.reason == DecodeReason.INVALID and "finite" in str(info.value)


def test_every_model_has_float_fields_checked():
    # t_h, p_reject, beta, capture_ms, q, h, trust, intensities ...: none escapes the check.
    assert {(Topic.ACTION, "beta"), (Topic.TABLES, "q"), (Topic.FACE_AUS, "intensities"),
            (Topic.TRUST, "trust")} <= set(FLOAT_FIELDS)


@pytest.mark.parametrize(("topic", "bad", "largest"), [
    (Topic.STATE, {"state_id": 2**63}, {"state_id": 2**63 - 1}),
    (Topic.STATE, {"actions": [0, 1, 2**64]}, {"actions": [0, 1, 2**63 - 1]}),
    (Topic.CONTROL, {"seed": -(2**63) - 1}, {"seed": -(2**63)}),
])
def test_integers_beyond_64_bits_are_refused(topic, bad, largest):
    with pytest.raises(DecodeError, match="does not fit 64 bits") as info:
        m.decode(topic, _payload(topic, **bad))
    assert info.value.reason == DecodeReason.INVALID
    m.decode(topic, _payload(topic, **largest))


def _has_int(tp: object) -> bool:
    return tp is int or any(_has_int(a) for a in typing.get_args(tp))


INT_FIELDS = [(topic, name) for topic, model in m.TOPIC_MODELS.items()
              for name, f in model.model_fields.items() if _has_int(f.annotation)]


@pytest.mark.parametrize(("topic", "field"), INT_FIELDS)
@pytest.mark.parametrize("bad", [2**63, -(2**63) - 1, 10**30, "9223372036854775808"])
def test_every_integer_field_is_bounded_to_64_bits(topic, field, bad):
    """The bound is the field's type (checked by pydantic-core): on the wire, a number sent as a
    string included, and in code alike."""
    model = m.TOPIC_MODELS[topic]
    data = fields_of(topic, m.encode(EXAMPLES[topic]))
    key = model.model_fields[field].alias or field
    data[key] = _first_leaf(data.get(key) or ([0] if data.get(key) == [] else None), bad)
    with pytest.raises(DecodeError) as info:
        m.decode(topic, wire(topic, data))
    assert info.value.reason == DecodeReason.INVALID and key in str(info.value)
    if bad == 2**63 and field not in ("frames_dropped", "frames_dropped_after_onset"):
        assert "does not fit 64 bits" in str(info.value)  # not pydantic's "less than ..."
    code = {**EXAMPLES[topic].model_dump(), field: _first_leaf(data[key], bad)}
    with pytest.raises(ValidationError):
        model(**code)


def test_every_model_has_int_fields_checked():
    assert {(Topic.STATE, "actions"), (Topic.CONTROL, "seed"), (Topic.ACK, "seqs"),
            (Topic.TRUST, "advised_actions"), (Topic.ADVICE, "clock_samples"),
            (Topic.CAMERA, "width")} <= set(INT_FIELDS)


@pytest.mark.parametrize("extra", [{"future": 2**63}, {"future": [1, {"n": -(2**64)}]},
                                   {"timestamp_ms": 10**19}, {"response_time_ms": 2**70}])
def test_an_integer_beyond_64_bits_is_refused_anywhere(extra):
    """An unknown field (dropped) or a float field would take it without complaint: the payload
    is refused all the same."""
    with pytest.raises(DecodeError, match="does not fit 64 bits") as info:
        m.decode("advice", _payload(Topic.ADVICE, **extra))
    assert info.value.reason == DecodeReason.INVALID


@pytest.mark.parametrize("extra", [{"future": "1234567890123456789012345"},
                                   {"future": 9223372036854775807, "more": -(2**63)},
                                   {"response_time_ms": 0.12345678901234567890123}])
def test_long_digit_runs_that_fit_are_taken(extra):
    msg = m.decode("advice", _payload(Topic.ADVICE, **extra))
    assert msg.request_id == "r1"


def test_schema_version_is_needed_on_the_wire_in_nested_messages_too():
    state, request = EXAMPLES[Topic.STATE], m.AdviceRequest(
        session_id=S, request_id="r1", state_id=4, options=[0, 3], episode=2, step=1)
    resume = m.Control(session_id=S, command="resume", handover=m.Handover(
        state=state, request=request))  # made in code: the versions are the default
    assert resume.handover.state.schema_version == 1  # type: ignore[union-attr]
    assert m.decode("control", m.encode(resume)) == resume
    data = json.loads(m.encode(resume))
    del data["handover"]["request"]["schema_version"]
    with pytest.raises(DecodeError, match="schema_version is missing") as info:
        m.decode("control", json.dumps(data).encode())
    assert info.value.reason == DecodeReason.SCHEMA_VERSION
    with pytest.raises(ValidationError, match="must be an integer"):
        m.State(**{**state.model_dump(), "schema_version": True})
    built = m.State.model_construct(**{k: v for k, v in state.model_dump().items()
                                       if k != "schema_version"})
    assert built == state and m.encode(built) == m.encode(state)


@pytest.mark.parametrize("protocol", ["/dev/zero", "../ex1a", "ex1a.yaml", "Ex1A", "", "a" * 65])
def test_control_protocol_is_a_name_never_a_path(protocol):
    with pytest.raises(DecodeError) as info:
        m.decode("control", _payload(Topic.CONTROL, protocol=protocol))
    assert info.value.reason == DecodeReason.INVALID and "protocol" in str(info.value)


def test_camera_frames_are_binary_and_the_old_json_is_refused():
    """Camera format 2: header length, JSON header, the image's own bytes (no base64); the
    format 1 message (JSON with ``data_b64``) and broken binaries get a clear reason."""
    jpeg = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 40
    frame = m.CameraFrame(session_id=S, episode=3, step=1, width=640, height=480,
                          encoding="jpeg", image=jpeg)
    raw = m.encode(frame)
    header, image = m.split_camera(raw)
    assert bytes(image) == jpeg and raw.endswith(jpeg) and len(raw) < len(jpeg) + 400
    assert "image" not in json.loads(bytes(header)) and b"data_b64" not in raw
    back = m.decode("camera", raw, session_id=S)
    assert back == frame and back.image == jpeg
    assert "image" not in back.model_dump(mode="json")  # what a recorder stores as the event
    old = {**json.loads(bytes(header)), "data_b64": "iVBORw0KGgo="}
    with pytest.raises(DecodeError) as info:
        m.decode("camera", json.dumps(old).encode())
    assert info.value.reason == DecodeReason.CAMERA_FORMAT and "format 1" in str(info.value)
    for broken, says in ((b"\x00\x00", "shorter"), (m.CAMERA_HEADER.pack(500) + b"{}", "500"),
                         (m.CAMERA_HEADER.pack(99_999) + b"x" * 99_999, "at most")):
        with pytest.raises(DecodeError) as info:
            m.decode("camera", broken)
        assert info.value.reason == DecodeReason.CAMERA_FORMAT and says in str(info.value)
    with pytest.raises(DecodeError) as info:  # a header that is no JSON object
        m.decode("camera", m.CAMERA_HEADER.pack(3) + b"abc" + jpeg)
    assert info.value.reason == DecodeReason.NOT_JSON


@pytest.mark.parametrize("topic", list(Topic))
def test_encode_and_as_record_are_pydantic_s_own_dumps(topic):
    """encode / as_record call the serializer without model_dump's wrapper: the same output."""
    msg = EXAMPLES[topic]
    if topic != Topic.CAMERA:
        assert m.encode(msg) == msg.model_dump_json(by_alias=True).encode()
    assert m.as_record(msg) == msg.model_dump(mode="json", by_alias=True)
    assert json.dumps(m.as_record(msg)) == json.dumps(msg.model_dump(mode="json", by_alias=True))
