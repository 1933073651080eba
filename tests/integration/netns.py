"""Linux network namespaces as hosts for the multi-host tests (test_stations_netns,
test_secure_netns): ``lab`` (a bridge, the router, the study server), ``booth-a``, ``booth-b``
and ``compute``, each joined to the bridge by a veth pair with a 10.77.0.x address. The
``hosts`` fixture (tests/integration/conftest.py) builds them, or skips with the reason they
cannot be made, and tears them down."""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from services.launch.supervisor import stop_processes

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "netns-token-0123456789abcdef"
NET = "10.77.0"
ROUTER = f"tcp/{NET}.1:7447"
SERVER = f"http://{NET}.1:8000"
CLONE_NEWNET = 0x40000000


def cannot_make_namespaces() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"lunaa-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def ip(*args: str, ns: str | None = None) -> None:
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(cmd)}: {done.stderr}"


class Hosts:
    """The four namespaces, their links and the processes started in them."""

    def __init__(self, tmp: Path) -> None:
        tag = str(os.getpid() % 100000)
        self.ns = {h: f"lunaa-{h}-{tag}" for h in ("lab", "booth-a", "booth-b", "compute")}
        self.tag = tag
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.made: list[str] = []

    def build(self) -> None:
        for ns in self.ns.values():
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("link", "set", "lo", "up", ns=ns)
        lab = self.ns["lab"]
        ip("link", "add", "br0", "type", "bridge", ns=lab)
        ip("addr", "add", f"{NET}.1/24", "dev", "br0", ns=lab)
        ip("link", "set", "br0", "up", ns=lab)
        for i, host in enumerate(("booth-a", "booth-b", "compute"), start=1):
            near, far = f"lb{i}x{self.tag}", f"lh{i}x{self.tag}"  # at most 15 characters
            ip("link", "add", near, "type", "veth", "peer", "name", far)
            ip("link", "set", near, "netns", lab)
            ip("link", "set", far, "netns", self.ns[host])
            ip("link", "set", near, "master", "br0", ns=lab)
            ip("link", "set", near, "up", ns=lab)
            ip("addr", "add", f"{NET}.{i + 1}/24", "dev", far, ns=self.ns[host])
            ip("link", "set", far, "up", ns=self.ns[host])

    def start(self, name: str, host: str, *args: str) -> subprocess.Popen[bytes]:
        lunaa = Path(sys.executable).parent / "lunaa"
        cli = [str(lunaa)] if lunaa.exists() else [sys.executable, "-m", "services.cli"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA_EXPERIMENTER_TOKEN": TOKEN,
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0", "LUNAA__ROBOT_SIM__CAMERA": "false"}
        with open(self.tmp / f"{name}.log", "wb") as log:
            p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *cli, *args],
                                 stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        self.procs[name] = p
        return p

    def service(self, name: str, host: str, service: str, *args: str) -> None:
        self.start(name, host, "service", service, "--mode", "client", "--connect", ROUTER,
                   *args)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        p.send_signal(signal.SIGKILL)
        p.wait(10)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                         for p in sorted(self.tmp.glob("*.log")))

    def close(self) -> None:
        stop_processes(self.procs.values())
        for ns in reversed(self.made):  # deleting a namespace removes its ends of the links
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for i in (1, 2, 3):  # a link made but not yet moved (a failure half-way) is in ours
            for end in (f"lb{i}x{self.tag}", f"lh{i}x{self.tag}"):
                subprocess.run(["ip", "link", "del", end], capture_output=True)


def in_netns(ns: str) -> ThreadPoolExecutor:
    """Worker threads inside namespace ``ns`` (a socket belongs to its creator's namespace, and
    threads they start inherit it): the test's HTTP and WebSocket clients stand in the lab."""
    libc = ctypes.CDLL(None, use_errno=True)

    def enter() -> None:
        fd = os.open(f"/var/run/netns/{ns}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"setns {ns}")
        finally:
            os.close(fd)

    return ThreadPoolExecutor(8, thread_name_prefix=f"in-{ns}", initializer=enter)
