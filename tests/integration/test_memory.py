"""200 sessions on one stack: each service's memory afterwards is within 10 % of its level after
the first session (issue 10.4). The study server (``lunaa serve``, its recorder and a SQLite
file), the learner, robot_sim (logic, no camera, no pace) and cue_fusion run as the processes
``lunaa up`` starts. Each session is created and started over the experimenter REST API, a
scripted advisor answers every request, the session plays one object, and the study server
marks it finished and sends the ``stop`` that makes every service let go of it (the test waits
for that ``stop``). Memory is each process's resident set (VmRSS of /proc/<pid>/status).
Nothing about time is asserted. ``LUNAA_TEST_MEMORY_SESSIONS=1300`` runs more sessions (for
docs/PERFORMANCE.md, "Memory per session"; the 10 % bound is the issue's, for 200).
"""

from __future__ import annotations

import os
from pathlib import Path

import httpx
import pytest
import zenoh

from services.common.polling import free_port, wait_until
from services.launch.children import serve_argv

from .conftest import Lab, ServiceProc
from .lifecycle_plan import ONE_OBJECT, right

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SESSIONS = int(os.environ.get("LUNAA_TEST_MEMORY_SESSIONS", "200"))
SERVICES = ("learner", "robot_sim", "cue_fusion")
TOKEN = "memory-token-0123456789abcdef"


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
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0", "LUNAA__ROBOT_SIM__MOTION_FRAMES": "0",
               "LUNAA_EXPERIMENTER_TOKEN": TOKEN}
    procs = {name: lab.service(name, *(["--sim", "logic"] if name == "robot_sim" else []))
             for name in SERVICES}
    port = free_port()
    server = ServiceProc("study_server", serve_argv(
        lab.endpoint, db=str(tmp_path / "memory.db"), host="127.0.0.1", port=port,
        log_level="warning"), tmp_path / "study_server.log", lab.env)
    lab.procs.append(server)
    procs["study_server"] = server
    z = lab.client()
    lab.wait_alive(z, *SERVICES)
    api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                       headers={"Authorization": f"Bearer {TOKEN}"})
    lab.closers.append(api.close)

    def healthy() -> bool:
        try:
            return api.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    wait_until(healthy, 60, "the study server", interval=0.1)
    participant = api.post("/api/participants", json={"code": "P-memory"}).json()["id"]
    after_first: dict[str, int] = {}
    for i in range(SESSIONS):
        r = api.post("/api/sessions", json={"participant_id": participant, "protocol": "one"})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        rec = lab.recorder(z, sid)
        advisor = lab.advisor(z, sid, right)
        assert api.post(f"/api/sessions/{sid}/start").status_code == 200
        # the server's stop once it recorded the last episode (marked finished before)
        rec.wait(lambda r: any(c.command == "stop" for c in r.of("control")), 30,
                 "the session finished and stopped by the study server")
        advisor.close()
        rec.close()
        lab.closers[:] = [api.close]
        if i == 0:
            after_first = {name: rss_kib(p) for name, p in procs.items()}
    assert api.get(f"/api/sessions/{sid}").json()["status"] == "finished"
    assert all(p.alive() for p in procs.values()), {n: p.log()[-2000:] for n, p in procs.items()}
    after_all = {name: rss_kib(p) for name, p in procs.items()}
    print(f"RSS KiB after 1 and after {SESSIONS} sessions:",
          {n: (after_first[n], after_all[n]) for n in procs})
    for name in procs:
        assert after_all[name] <= 1.10 * after_first[name], (name, after_first[name],
                                                             after_all[name])
