"""Session lifecycle over real Zenoh: sessions come and go, and each service lets go of them.

The learner, robot_sim (logic) and cue_fusion run in this process on a router of their own; a
scripted advisor answers every request. Each session plays its one object and then gets the
``stop`` the study server sends when a session finishes. Afterwards no service holds anything
of any of them: sessions, deadlines, advice windows, declared publishers.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common.keys import new_session_id
from services.common.settings import RobotSimSettings, Settings, ZenohSettings
from tests.integration.lifecycle_plan import ONE_OBJECT, right

from .conftest import Lab, wait_until

pytestmark = pytest.mark.integration
SESSIONS = 20


@pytest.fixture
def nodes(endpoint: str, router: zenoh.Session, tmp_path: Path) -> Iterator[dict[str, Any]]:
    from services.cue_fusion import node as cue_fusion
    from services.learner import node as learner
    from services.robot_sim import node as robot_sim

    (tmp_path / "one.yaml").write_text(ONE_OBJECT)
    settings = Settings(zenoh=ZenohSettings(mode="client", connect=[endpoint]),
                        protocol_dir=tmp_path, robot_sim=RobotSimSettings(sim="logic",
                                                                          camera=False))
    stop = threading.Event()
    ready: queue.Queue[tuple[str, Any]] = queue.Queue()
    threads = [threading.Thread(target=m.main, args=(settings, stop, lambda n, k=k:
                                                     ready.put((k, n))), daemon=True)
               for k, m in (("cue_fusion", cue_fusion), ("learner", learner),
                            ("robot_sim", robot_sim))]
    for t in threads:
        t.start()
    got = dict(ready.get(timeout=30) for _ in threads)
    wait_until(lambda: got["learner"].cue_fusion_alive, 20, what="the learner seeing cue_fusion")
    yield got
    stop.set()
    for t in threads:
        t.join(20)
        assert not t.is_alive()


def test_finished_sessions_are_let_go_by_every_service(lab: Lab, nodes: dict[str, Any]) -> None:
    z = lab.client()
    for _ in range(SESSIONS):
        sid = new_session_id("life")
        rec = lab.recorder(z, sid)
        advisor = lab.advisor(z, sid, right)
        lab.control(z, sid, "start", protocol="one")
        rec.wait(lambda r: r.of("episode") and r.of("certainty"), 20, "the episode, advised")
        lab.control(z, sid, "stop")  # as the study server does once the session finished
        for name, node in nodes.items():
            wait_until(lambda n=node, s=sid: s not in n.sessions, 10,
                       what=f"{name} let go of {sid}")
        advisor.close()
        rec.close()
    robot, learner, cue = nodes["robot_sim"], nodes["learner"], nodes["cue_fusion"]
    for name, node in nodes.items():
        with node.lock:
            assert not node.sessions, name
            pubs = node.pubs.pubs  # the Outbox's declared publishers (services/common/outbox)
            assert not pubs._pubs and not pubs._of_session, name
            assert not node.pubs._keep and not any(node.pubs._kept.values()), name
    with learner.lock:
        assert not learner.deadlines
        assert not learner.early and not learner.no_state_yet and not learner._started_by
    with cue.lock:
        assert not cue._gates
    assert robot.transitions >= 4 * SESSIONS
    assert cue.certainties >= SESSIONS
