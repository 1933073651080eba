"""Decodes per second of every topic's payload, and models built in code per second.

    .venv/bin/python bench/bench_decode.py                               # this checkout
    .venv/bin/python bench/bench_decode.py --against /work/wt-baseline   # and another, alternating

``decode`` is what every process on the live path runs on each Zenoh sample
(``services.common.messages.decode_sample``: the key, the JSON, the pydantic checks); the
recorder also dumps each message to the dict it stores (``as_record``, or ``model_dump(mode=
"json")`` in a checkout without it), shown as ``+dump``. ``build`` is a model made in code from
keyword arguments (a node's own messages), ``encode`` its payload bytes (every publisher).
With ``--against`` the other checkout's ``services/common/messages.py`` is loaded beside this one
(under another module name, with this checkout's ``keys`` and ``ids``) and both are timed in
turns in one run, so the machine's load falls on both alike; the ratio is theirs / ours.
Each figure is the best of ``--repeat`` rounds of ``--number`` calls (microseconds per call).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import timeit
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import messages  # noqa: E402
from services.common.keys import Topic, build_ack_key, build_key  # noqa: E402

S = "bench-7f3a"
TIMING = {"onset_source": "paint", "onset_frame_ms": 81234.5, "onset_paint_ms": 81240.1,
          "input_event_ms": 82950.7, "input_event_type": "pointerdown",
          "page_time_origin_ms": 1.7662e12, "frame_interval_ms": 16.7, "frames_dropped": 0,
          "frames_dropped_after_onset": 0, "clock_resolution_ms": 0.1,
          "cross_origin_isolated": False, "clock_offset_ms": -3.2, "clock_offset_bound_ms": 1.4,
          "clock_drift_ppm": 12.0, "clock_samples": 40}
#: One realistic set of fields per topic (the examples of tests/common/test_messages.py, the
#: advice with the tablet's timing fields as the study server records it).
FIELDS: dict[Topic, dict[str, Any]] = {
    Topic.CONTROL: {"command": "start", "protocol": "ex1a", "variant": "lunaa-cr", "seed": 3},
    Topic.STATE: {"episode": 2, "step": 1, "state_id": 4, "actions": [0, 1, 2],
                  "action_names": ["GO-TO-OBJECT", "GRASP", "DROP"], "object_id": "o1",
                  "state_name": "EMPTY/AT-HOME", "run": 1, "phase": "run"},
    Topic.ADVICE_REQUEST: {"request_id": "r1a2b3c4d5e6f708", "state_id": 4, "options": [0, 3],
                           "option_names": ["GO-TO-BOX-1", "GO-TO-BOX-2"], "episode": 2,
                           "step": 1, "timeout_ms": 10000.0, "state_name": "HELD/AT-HOME"},
    Topic.ADVICE: {"request_id": "r1a2b3c4d5e6f708", "action": 3, "response_time_ms": 1710.6,
                   "options_shown_at_ms": 1.7662e12, "advisor": "tablet",
                   "client_sent_at_ms": 1.76620000171e12, "server_received_at_ms": 1.7662e12,
                   "picture_episode": 2, "picture_step": 1, "rt_bound_ms": 2.1,
                   "onset_server_ms": 1.7662e12, "onset_server_bound_ms": 2.5, **TIMING},
    Topic.FACE_AUS: {"frame": 12, "capture_ms": 1.7e12, "confidence": 0.97, "success": True,
                     "intensities": {f"AU{i:02d}": 0.1 * i for i in
                                     (1, 2, 4, 5, 6, 7, 9, 10, 12, 14, 15, 17, 20, 23, 25, 26,
                                      45)}},
    Topic.CERTAINTY: {"request_id": "r1a2b3c4d5e6f708", "b_i": 0.8, "rt": 0.83, "f": 0.7,
                      "pool": "lop", "response_time_ms": 2560.0, "n_face_frames": 70},
    Topic.ACTION: {"request_id": "r1a2b3c4d5e6f708", "episode": 2, "step": 1, "state_id": 4,
                   "action": 2, "source": "policy", "advised_action": 3, "rejected": True,
                   "t_h": 0.2, "t_q": 0.4, "beta": 0.5, "p_reject": 0.6, "b_i": 0.8,
                   "b_i_source": "cue_fusion"},
    Topic.TRANSITION: {"episode": 2, "step": 3, "state_id": 4, "action": 2, "reward": -10.0,
                       "next_state_id": 0, "done": True, "request_id": "r1a2b3c4d5e6f708"},
    Topic.EPISODE: {"episode": 2, "return_": 10.0, "steps": 6, "feedback_shown": True,
                    "success": True, "object_id": "o1", "run": 1},
    Topic.TRUST: {"episode": 2, "trust": [0.5, None, 0.1] * 4,
                  "advised_actions": [1, None, 2] * 4, "t_q": 0.1},
    Topic.CAMERA: {"episode": 0, "step": 1, "width": 320, "height": 240, "encoding": "jpeg",
                   "image": b"\xff\xd8\xff\xe0" + bytes(range(256)) * 40},
    Topic.TABLES: {"episode": 1, "q": [[0.0, 1.5, -2.25, 3.0]] * 12,
                   "h": [[0.0, 0.1, 0.0, 0.0]] * 12, "trust": [None, 0.4, 0.9] * 4},
    Topic.ACK: {"producer": "robot_sim.default.0a1b2c3d", "seqs": list(range(1, 9))},
    Topic.HOLD: {"service": "robot_sim", "instance": "default", "reason": "no_recorder",
                 "since_ms": 1.7e12, "until_ms": 1.7e12 + 5000},
}


def load_other(checkout: Path) -> ModuleType:
    """``services/common/messages.py`` of another checkout, as a module of its own."""
    spec = importlib.util.spec_from_file_location(
        "other_messages", checkout / "services" / "common" / "messages.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["other_messages"] = module
    spec.loader.exec_module(module)
    return module


def cases(mod: ModuleType) -> dict[str, tuple[str, bytes, Any]]:
    """Per topic: the key, the payload, the keyword arguments of the model."""
    out = {}
    for topic, fields in FIELDS.items():
        kwargs = {"session_id": S, "timestamp_ms": 1.7662e12, **fields}
        msg = mod.TOPIC_MODELS[topic](**kwargs)
        key = (build_ack_key(S, kwargs["producer"]) if topic == Topic.ACK
               else build_key(S, topic))
        out[topic.value] = (key, mod.encode(msg), kwargs)
    return out


def timings(mod: ModuleType, number: int, repeat: int) -> dict[str, tuple[float, ...]]:
    """Per topic: µs per decode_sample, per decode + dump, per build from kwargs, per encode."""
    out = {}
    as_record = getattr(mod, "as_record", None) or (
        lambda msg: msg.model_dump(mode="json", by_alias=True))
    for topic, (key, raw, kwargs) in cases(mod).items():
        model = mod.TOPIC_MODELS[topic]
        built = model(**kwargs)
        def decode(key: str = key, raw: bytes = raw) -> Any:
            return mod.decode_sample(key, raw)

        def dump(key: str = key, raw: bytes = raw) -> Any:
            return as_record(mod.decode_sample(key, raw)[1])

        def build(model: Any = model, kwargs: dict[str, Any] = kwargs) -> Any:
            return model(**kwargs)

        def encode(msg: Any = built) -> Any:
            return mod.encode(msg)

        funcs = (decode, dump, build, encode)
        out[topic] = tuple(min(timeit.repeat(f, number=number, repeat=repeat)) / number * 1e6
                           for f in funcs)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", type=Path, help="another checkout to time beside this one")
    ap.add_argument("--number", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2, help="turns of each checkout (--against)")
    args = ap.parse_args(argv)
    mods = {"this": messages}
    if args.against is not None:
        mods["other"] = load_other(args.against.resolve())
        # the same payloads must decode alike in both, or the comparison means nothing
        theirs = cases(mods["other"])
        for topic, (key, raw, _) in cases(messages).items():
            assert raw == theirs[topic][1], topic  # encoded alike
            a = messages.decode_sample(key, raw)[1].model_dump(mode="json", by_alias=True)
            b = mods["other"].decode_sample(key, raw)[1].model_dump(mode="json", by_alias=True)
            assert a == b, (topic, a, b)
    best: dict[str, dict[str, list[float]]] = {}
    for _ in range(args.rounds if len(mods) > 1 else 1):
        for name, mod in mods.items():
            for topic, t in timings(mod, args.number, args.repeat).items():
                row = best.setdefault(name, {}).setdefault(topic, list(t))
                best[name][topic] = [min(x, y) for x, y in zip(row, t, strict=True)]
    print(f"load {os.getloadavg()[0]:.2f}; µs per call, best of {args.repeat} x {args.number}"
          + (f", {args.rounds} alternating rounds; 'x' = other / this" if len(mods) > 1 else ""))
    cols = f"{'decode':>8} {'+dump':>8} {'build':>8} {'encode':>8}"
    head = f"{'topic':<15} {'bytes':>6} {cols}"
    if len(mods) > 1:
        head += f"   {'other:':<7}{cols}   x dec  x dump x build x enc"
    print(head)
    tot = {name: [0.0] * 4 for name in mods}
    for topic, (_, raw, _) in cases(messages).items():
        ours = best["this"][topic]
        line = f"{topic:<15} {len(raw):>6} " + " ".join(f"{v:8.2f}" for v in ours)
        if len(mods) > 1:
            theirs = best["other"][topic]
            line += "   " + " " * 7 + " ".join(f"{v:8.2f}" for v in theirs) + "   " + "  ".join(
                f"{b / a:5.2f}" for a, b in zip(ours, theirs, strict=True))
        print(line)
        for name in mods:
            tot[name] = [x + y for x, y in zip(tot[name], best[name][topic], strict=True)]
    line = f"{'all topics':<15} {'':>6} " + " ".join(f"{v:8.2f}" for v in tot["this"])
    if len(mods) > 1:
        line += "   " + " " * 7 + " ".join(f"{v:8.2f}" for v in tot["other"]) + "   " + "  ".join(
            f"{b / a:5.2f}" for a, b in zip(tot["this"], tot["other"], strict=True))
    print(line)


if __name__ == "__main__":
    main()
