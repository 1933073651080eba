"""200 sessions on one stack: each service's memory afterwards is within 10 % of its level after
the first session (issue 10.4). The learner, robot_sim (logic, no camera, no pace) and cue_fusion
run as the processes ``lunaa up`` starts; a scripted advisor answers every request; each session
plays one object and gets the ``stop`` the study server sends when a session finishes. Memory is
each process's resident set (VmRSS of /proc/<pid>/status). Nothing about time is asserted.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from services.common.keys import new_session_id

from .conftest import Lab, ServiceProc
from .test_lifecycle import ONE_OBJECT, right

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SESSIONS = 200
SERVICES = ("learner", "robot_sim", "cue_fusion")


def rss_kib(proc: ServiceProc) -> int:
    """The process's resident set size in KiB (VmRSS of /proc/<pid>/status)."""
    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {proc.name} (pid {proc.pid})")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_200_sessions_leave_each_services_memory_within_10_percent(
        lab: Lab, router: zenoh.Session, tmp_path: Path) -> None:
    (tmp_path / "one.yaml").write_text(ONE_OBJECT)
    lab.env = {"LUNAA__PROTOCOL_DIR": str(tmp_path), "LUNAA__ROBOT_SIM__CAMERA": "false",
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0", "LUNAA__ROBOT_SIM__MOTION_FRAMES": "0"}
    procs = {name: lab.service(name, *(["--sim", "logic"] if name == "robot_sim" else []))
             for name in SERVICES}
    z = lab.client()
    lab.wait_alive(z, *SERVICES)
    after_first: dict[str, int] = {}
    for i in range(SESSIONS):
        sid = new_session_id("mem")
        rec = lab.recorder(z, sid)
        advisor = lab.advisor(z, sid, right)
        lab.control(z, sid, "start", protocol="one")
        rec.wait(lambda r: r.of("episode") and r.of("certainty"), 30, "the episode, advised")
        lab.control(z, sid, "stop")  # as the study server does once the session finished
        advisor.close()
        rec.close()
        lab.closers.clear()
        if i == 0:
            after_first = {name: rss_kib(p) for name, p in procs.items()}
    assert all(p.alive() for p in procs.values()), {n: p.log()[-2000:] for n, p in procs.items()}
    after_all = {name: rss_kib(p) for name, p in procs.items()}
    print(f"RSS KiB after 1 and after {SESSIONS} sessions:",
          {n: (after_first[n], after_all[n]) for n in SERVICES})
    for name in SERVICES:
        assert after_all[name] <= 1.10 * after_first[name], (name, after_first[name],
                                                             after_all[name])
