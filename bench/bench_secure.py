"""What security costs on the bus: round trips and session opening, plain TCP vs TLS + usrpwd + ACL.

    .venv/bin/python bench/bench_secure.py                 # 1000 round trips per setup
    .venv/bin/python bench/bench_secure.py --samples 3000

One process holds a Zenoh router (the Python binding, as ``lunaa up`` embeds it) and two client
sessions: the "study server" puts ``advice``, the "learner" answers each with an ``action``
(both with the decision topics' QoS), the study server's subscriber takes the action. A round
trip is client -> router -> client -> router -> client, as advice -> action in a session.
Setups: plain ``tcp/`` and the ``lunaa secure init`` files (``tls/``, credentials, the
deny-by-default access list, each session with its role's config). Also timed: opening a client
session (TCP connect, TLS handshake, authentication). Figures are printed; docs/PERFORMANCE.md
("Security") records them.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from pathlib import Path

from services import secure
from services.common import bus
from services.common.polling import free_port
from services.common.settings import ZenohSettings

PAYLOAD = b'{"schema_version": 1, "padding": "' + b"x" * 200 + b'"}'


def run(label: str, router_config: Path | None, configs: dict[str, Path | None],
        scheme: str, samples: int) -> None:
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    router = bus.open_router(endpoint, config_file=router_config)

    def settings(role: str) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[endpoint], config_file=configs[role])

    opens = []
    for _ in range(20):
        t0 = time.perf_counter()
        bus.open_session(settings("learner")).close()
        opens.append((time.perf_counter() - t0) * 1000)
    server, learner = bus.open_session(settings("study_server")), bus.open_session(
        settings("learner"))
    got = threading.Event()
    action = bus.declare_publisher(learner, "lunaa/v1/bench/action")
    subs = [learner.declare_subscriber("lunaa/v1/*/*", lambda s: action.put(PAYLOAD)
                                       if str(s.key_expr).endswith("/advice") else None),
            server.declare_subscriber("lunaa/v1/**", lambda s: got.set()
                                      if str(s.key_expr).endswith("/action") else None)]
    advice = bus.declare_publisher(server, "lunaa/v1/bench/advice")
    bus.wait_matched(server, "lunaa/v1/bench/advice")
    bus.wait_matched(learner, "lunaa/v1/bench/action")
    rtts = []
    for i in range(samples + 50):
        got.clear()
        t0 = time.perf_counter()
        advice.put(PAYLOAD)
        if not got.wait(10):
            raise SystemExit(f"{label}: round trip {i} lost")
        if i >= 50:  # warm-up
            rtts.append((time.perf_counter() - t0) * 1000)
    for x in (*subs, advice, action):
        x.undeclare()
    server.close()
    learner.close()
    router.close()
    q = statistics.quantiles(rtts, n=100)
    print(f"{label:<28} round trip ms: median {statistics.median(rtts):.3f}  p95 {q[94]:.3f}  "
          f"p99 {q[98]:.3f}  (n={len(rtts)});  open session ms: median "
          f"{statistics.median(opens):.1f}  max {max(opens):.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = secure.init(Path(tmp) / "lab")
        run("plain tcp", None, {"learner": None, "study_server": None}, "tcp", args.samples)
        run("tls + usrpwd + acl", d / "router.json5",
            {r: d / f"{r}.json5" for r in ("learner", "study_server")}, "tls", args.samples)


if __name__ == "__main__":
    main()
