"""Key layout: round trips, wildcards and rejection of unsafe ids."""

import pytest

from services.common import keys
from services.common.keys import InvalidKey, Topic


@pytest.mark.parametrize("topic", [t for t in Topic if t is not Topic.ACK])
def test_build_parse_round_trip_every_topic(topic):
    key = keys.build_key("s-1.a_B", topic)
    assert key == f"lunaa/v1/s-1.a_B/{topic.value}"
    assert keys.parse_key(key) == ("s-1.a_B", topic)


def test_an_ack_key_names_its_producer_and_the_old_form_is_refused_with_the_new_one():
    producer = keys.build_producer_id("robot_sim", "booth-2", "0a1b2c3d")
    assert producer == "robot_sim.booth-2.0a1b2c3d"
    key = keys.build_ack_key("s1", producer)
    assert key == "lunaa/v1/s1/ack/robot_sim.booth-2.0a1b2c3d"
    assert keys.parse_key(key) == ("s1", Topic.ACK)
    assert keys.parse_ack_key(key) == ("s1", producer)
    assert keys.ack_wildcard(producer) == "lunaa/v1/*/ack/robot_sim.booth-2.0a1b2c3d"
    assert keys.topic_wildcard(Topic.ACK) == keys.ack_wildcard() == "lunaa/v1/*/ack/*"
    assert keys.service_acks_wildcard("robot_sim") == "lunaa/v1/*/ack/robot_sim.$*"
    with pytest.raises(InvalidKey, match="build_ack_key"):
        keys.build_key("s1", Topic.ACK)
    with pytest.raises(InvalidKey, match=r"older contract: .*lunaa/v1/\{session_id\}/ack/"):
        keys.parse_key("lunaa/v1/s1/ack")  # before 2026-12-24 (docs/PROTOCOL.md §6)
    for bad in ("a/b", "a*", "", "x" * 161, "l$*"):
        with pytest.raises(InvalidKey):
            keys.build_ack_key("s1", bad)
    for bad in ("lunaa/v1/s1/ack/a*", "lunaa/v2/s1/ack/p", "lunaa/v1/services/ack/p",
                "lunaa/v1/s1/state/p"):
        with pytest.raises(InvalidKey):
            keys.parse_key(bad)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a#b", "q?", "@admin", "a b", "x~y",
                                 "services", "é", "a" * 129])
def test_bad_session_ids_rejected(bad):
    assert not keys.is_valid_session_id(bad)
    with pytest.raises(InvalidKey):
        keys.build_key(bad, "advice")


@pytest.mark.parametrize("raw", ["lab/2024 P07", "a*b$c#d?e", "services", "~x", "ümlaut", "%41"])
def test_encode_session_id_round_trip(raw):
    sid = keys.encode_session_id(raw)
    assert keys.is_valid_session_id(sid)
    for ch in "/*$#?@~":
        assert ch not in sid
    assert keys.decode_session_id(sid) == raw
    assert keys.parse_key(keys.build_key(sid, "state")).session_id == sid


def test_new_session_ids_are_valid_and_distinct():
    a, b = keys.new_session_id(), keys.new_session_id()
    assert a != b and keys.is_valid_session_id(a)


@pytest.mark.parametrize("bad", ["lunaa/v1/s1", "lunaa/v1/s1/advice/x", "other/v1/s1/advice",
                                 "lunaa/v1/s1/ack",
                                 "lunaa/v2/s1/advice", "lunaa/v1/s1/nope", "lunaa/v1/a*/advice",
                                 "lunaa/v1/services/advice"])
def test_parse_key_rejects(bad):
    with pytest.raises(InvalidKey):
        keys.parse_key(bad)


def test_unknown_topic_named_in_error():
    with pytest.raises(InvalidKey, match="unknown topic 'bogus'"):
        keys.build_key("s1", "bogus")


def test_liveliness_round_trip_and_rejection():
    key = keys.build_liveliness_key("learner", "host-1.42")
    assert key == "lunaa/v1/services/learner/host-1.42"
    assert keys.parse_liveliness_key(key) == ("learner", "host-1.42")
    with pytest.raises(InvalidKey):
        keys.build_liveliness_key("learner", "a/b")
    with pytest.raises(InvalidKey):
        keys.parse_liveliness_key("lunaa/v1/s1/advice")


def test_wildcards():
    assert keys.topic_wildcard("advice") == "lunaa/v1/*/advice"
    assert keys.session_wildcard("s1") == "lunaa/v1/s1/**"
    assert keys.liveliness_wildcard() == "lunaa/v1/services/*/*"
    assert keys.liveliness_wildcard("robot_sim") == "lunaa/v1/services/robot_sim/*"
    assert keys.build_tables_key("s1") == "lunaa/v1/s1/tables"
    with pytest.raises(InvalidKey):
        keys.session_wildcard("*")


def test_every_encoded_session_id_matches_the_one_id_pattern() -> None:
    import re

    from services.common.ids import SESSION_ID_PATTERN
    from services.common.keys import encode_session_id

    for raw in ("lab/2024 P07", "ü~x", "services", "a.b-c_d", "%41"):
        sid = encode_session_id(raw)
        assert re.match(SESSION_ID_PATTERN, sid), sid


def test_the_resend_twin_of_a_session_key_expression() -> None:
    from services.common.keys import ALL_SESSIONS_WILDCARD, build_resend_key, resend_key_expr

    assert resend_key_expr(ALL_SESSIONS_WILDCARD) == "lunaa/v1/resend/*/*"
    assert resend_key_expr("lunaa/v1/s-1/state") == build_resend_key("s-1", "state")
