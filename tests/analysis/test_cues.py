"""Cue analysis, pure: advice records from events, indicators, Wilcoxon z, corrupt payloads."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import stats

from services.analysis.cues import (
    CorruptSession,
    apply_indicators,
    extract,
    per_participant,
    signed_rank,
    summarise,
    validate,
)
from services.protocols import load_protocol

SID = "s-test"
T0 = 1_700_000_000_000.0


class Log:
    """Builds a session's event list the way the recorder stores it."""

    def __init__(self) -> None:
        self.events: list[tuple[int, str, dict[str, Any], float]] = []

    def add(self, topic: str, **payload: Any) -> dict[str, Any]:
        p = {"schema_version": 1, "session_id": SID, "timestamp_ms": T0, **payload}
        self.events.append((len(self.events) + 1, topic, p, p["timestamp_ms"]))
        return p

    def advise(self, rid: str, episode: int, step: int, state_id: int, state_name: str,
               object_id: str, action: int, rt_ms: float, shown: float | None,
               options: list[int]) -> None:
        self.add("state", episode=episode, step=step, state_id=state_id, actions=options,
                 state_name=state_name, object_id=object_id)
        self.add("advice_request", request_id=rid, state_id=state_id, options=options,
                 episode=episode, step=step, timestamp_ms=(shown or T0) - 5.0)
        self.add("advice", request_id=rid, action=action, response_time_ms=rt_ms,
                 options_shown_at_ms=shown, timestamp_ms=(shown or T0) + rt_ms + 20.0)

    def face(self, t_ms: float, level: float, frame: int) -> None:
        self.add("face_aus", frame=frame, capture_ms=t_ms, confidence=0.95, success=True,
                 intensities={"AU01": level, "AU04": 0.0, "AU45": 5.0 * (frame % 2)})


def test_extract_classifies_states_objects_and_correctness() -> None:
    proto = load_protocol("ex2")  # 3 boxes: states s = weight * 5 + position
    log = Log()
    # episode 0 is feathers-1 (known, LOW -> light box 1); episode 6 is mixed-half (unknown, HIGH)
    log.advise("r1", 0, 0, 0, "EMPTY/AT-HOME", "feathers-1", 0, 900.0, T0, [0, 3, 4, 5])
    log.advise("r2", 0, 2, 11, "LOW/AT-OBJECT", "feathers-1", 3, 1100.0, T0 + 2000, [3, 4, 5])
    log.advise("r3", 6, 2, 6, "HIGH/AT-OBJECT", "mixed-half", 4, 3000.0, T0 + 5000, [3, 4, 5])
    # face frames: still in the first window, moving in the third (AU45 blinks are excluded)
    for i in range(10):
        log.face(T0 + 100 * i, 0.2, i)
        log.face(T0 + 5000 + 100 * i, 0.2 + 0.1 * (i % 2), 100 + i)
    recs = extract(validate(log.events), proto, session_id=SID, participant="p1")
    assert [r.groups for r in recs] == [["non_sorting"], ["sorting", "sorting_known"],
                                        ["sorting", "sorting_unknown"]]
    assert [r.correct for r in recs] == [True, True, False]  # medium (GO-TO-BOX-2) is wrong
    assert recs[2].optimal == 5  # HIGH -> heavy box 3
    assert recs[0].fb == 0.0 and recs[0].n_frames == 10  # 0 .. 900 ms, both ends included
    assert recs[1].fb is None  # no frames in its window
    assert recs[2].fb == pytest.approx(0.1)  # AU01 alternates by 0.1 each frame
    assert recs[2].window_ms == (T0 + 5000, T0 + 8000)


def test_window_falls_back_to_request_and_advice_times() -> None:
    proto = load_protocol("ex1a")
    log = Log()
    log.advise("r1", 0, 0, 0, "EMPTY/AT-HOME", "blue-1", 0, 700.0, None, [0, 3, 4])
    (r,) = extract(validate(log.events), proto, session_id=SID, participant="p")
    assert r.window_ms == (T0 - 5.0, T0 + 720.0)
    assert r.known is None and r.groups == ["non_sorting"]  # Ex.1A has no familiarisation


def test_validate_names_the_bad_event() -> None:
    log = Log()
    log.add("control", command="start", protocol="ex1a")
    log.add("advice", request_id="r1")  # no action, no response time
    with pytest.raises(CorruptSession, match=r"event 2 \(advice\)"):
        validate(log.events)
    with pytest.raises(CorruptSession, match="not a JSON object"):
        validate([(1, "state", "oops", 0.0)])  # type: ignore[list-item]
    with pytest.raises(CorruptSession, match="event 1 \\(weird\\)"):
        validate([(1, "weird", {}, 0.0)])
    # camera frames are recorded as metadata (no image): not a reason to skip a session
    meta = {"schema_version": 1, "session_id": SID, "episode": 0, "step": 0, "width": 320,
            "height": 240, "encoding": "png", "data_len": 1234}
    assert validate([(1, "camera", meta, 0.0)]) == [(1, "camera", meta, 0.0)]


def _records(rts: dict[str, list[float]]) -> list[Any]:
    """Records of one participant per key: 'p:group' -> response times."""
    proto = load_protocol("ex2")
    out = []
    for key, values in rts.items():
        code, group = key.split(":")
        log = Log()
        for i, rt in enumerate(values):
            if group == "non_sorting":
                log.advise(f"r{i}", 0, 0, 0, "EMPTY/AT-HOME", "feathers-1", 0, rt, T0, [0, 3])
            else:
                ep, oid = (0, "feathers-1") if group == "known" else (6, "mixed-half")
                log.advise(f"r{i}", ep, 2, 11, "LOW/AT-OBJECT", oid, 3, rt, T0, [3, 4, 5])
        out += extract(validate(log.events), proto, session_id=f"s-{code}", participant=code)
    return out


def test_indicators_use_mean_and_max_rt_and_no_face() -> None:
    recs = _records({"a:non_sorting": [1000, 1000], "a:known": [1000], "a:unknown": [5000]})
    th = apply_indicators(recs)
    assert th["rt_min_ms"] == pytest.approx(np.mean([1000, 1000, 1000, 5000]))
    assert th["rt_max_ms"] == 5000 and th["face"] is False and th["fb_max"] is None
    assert [r.rt for r in recs] == [1.0, 1.0, 1.0, 0.0]
    assert all(r.f is None and r.b_lop is None for r in recs)


def test_per_participant_medians_and_shares() -> None:
    recs = _records({"a:non_sorting": [1000, 2000, 9000], "a:unknown": [3000]})
    apply_indicators(recs)
    pp = per_participant(recs)
    assert pp["a"]["non_sorting"]["rt_ms"] == 2000
    assert pp["a"]["sorting_unknown"]["incorrect"] == 0.0  # LOW -> box 1 advised: right
    assert pp["a"]["sorting"]["rt_ms"] == 3000


def test_signed_rank_z_is_the_normal_approximation() -> None:
    a = [2.0, 3.1, 2.7, 4.0, 3.3, 2.2, 5.0, 2.9]
    b = [1.0, 1.2, 2.9, 1.5, 1.3, 2.2, 1.1, 1.4]  # one zero difference, dropped (wilcox)
    res = signed_rank(a, b)
    d = np.array(a) - np.array(b)
    d = d[d != 0]
    n = len(d)
    ranks = stats.rankdata(np.abs(d))
    t = min(ranks[d > 0].sum(), ranks[d < 0].sum())
    z = (t - n * (n + 1) / 4) / np.sqrt(n * (n + 1) * (2 * n + 1) / 24)
    assert res["n"] == 8 and res["n_nonzero"] == 7 and res["statistic"] == t
    assert res["z"] == pytest.approx(abs(z)) and res["z_signed"] > 0
    assert res["p"] == pytest.approx(2 * stats.norm.sf(abs(z)))
    assert signed_rank(b, a)["z_signed"] < 0


def test_signed_rank_edge_cases() -> None:
    same = signed_rank([1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    assert same["z"] == 0.0 and same["p"] == 1.0 and "zero" in same["note"]
    one = signed_rank([1.0], [2.0])
    assert one["z"] is None and one["p"] is None and "fewer than 2" in one["note"]


def test_summarise_compares_every_pair_present() -> None:
    recs = _records({f"{c}:{g}": v for c in "abcde" for g, v in (
        ("non_sorting", [1200, 1300]), ("known", [1100, 1150]), ("unknown", [2600, 2400]))})
    s = summarise(recs)
    assert s["n_participants"] == 5 and s["n_sessions"] == 5
    pairs = {(t["metric"], t["a"], t["b"]) for t in s["tests"]}
    assert ("rt_ms", "sorting_unknown", "sorting_known") in pairs
    assert ("rt", "sorting_unknown", "non_sorting") in pairs
    t = next(t for t in s["tests"]
             if (t["metric"], t["a"], t["b"]) == ("rt_ms", "sorting_unknown", "sorting_known"))
    assert t["n"] == 5 and t["median_a"] == 2500 and t["median_b"] == 1125
    assert s["groups"]["sorting_unknown"]["rt"]["median"] < 1.0


def test_a_session_of_one_run_is_complete_with_that_run() -> None:
    from services.analysis.load import expected_episodes

    proto = load_protocol("ex2")
    start = {"schema_version": 1, "session_id": SID, "command": "start", "protocol": "ex2"}
    assert expected_episodes(proto, [(1, "control", start, 0.0)]) == 22
    assert expected_episodes(proto, [(1, "control", {**start, "run": 0}, 0.0)]) == 4
    assert expected_episodes(proto, [(1, "control", {**start, "run": 2}, 0.0)]) == 6
    assert expected_episodes(proto, []) == 22
