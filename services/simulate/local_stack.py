"""``lunaa simulate``'s own local stack: an embedded Zenoh router, the services and a
``lunaa serve`` child, started from :mod:`services.launch.children` (the real processes)."""

from __future__ import annotations

import contextlib
import json
import ssl
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from services.common.defaults import TOKEN_ENV, TOKEN_HANDED_OVER_ENV, new_token
from services.common.liveliness import LiveServices
from services.common.polling import free_port, wait_until
from services.launch.children import SERVICES as _SERVICES
from services.launch.children import serve_argv, service_argv
from services.launch.supervisor import Child, Supervisor

SERVICES = tuple(_SERVICES)
START_TIMEOUT_S = 60.0


class StackError(RuntimeError):
    """The stack did not come up (a child died or a timeout passed); the message says which."""


class Api:
    """Experimenter REST client (Bearer token) of a study server; stdlib only."""

    def __init__(self, base_url: str, token: str, timeout_s: float = 15.0, *,
                 cafile: str | None = None) -> None:
        self.base = base_url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        #: HTTPS and wss verified against ``cafile`` (the lab CA), else the system's CAs.
        self.ssl_context = ssl.create_default_context(cafile=cafile) if cafile else None

    def call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"{self.base}{path}", data=data, method=method, headers={
            "Authorization": f"Bearer {self.token}", "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s,
                                        context=self.ssl_context) as r:
                text = r.read().decode()
        except urllib.error.HTTPError as err:
            detail = err.read().decode(errors="replace")[:300]
            raise RuntimeError(f"{method} {path}: HTTP {err.code}: {detail}") from None
        return json.loads(text) if text else None

    def unhealthy(self) -> str | None:
        """None when ``/healthz`` answers 200, else why not (e.g. an HTTPS certificate that
        is not trusted)."""
        try:
            with urllib.request.urlopen(f"{self.base}/healthz", timeout=5,
                                        context=self.ssl_context) as r:
                return None if r.status == 200 else f"/healthz answers {r.status}"
        except urllib.error.URLError as err:
            if isinstance(err.reason, ssl.SSLCertVerificationError):
                return (f"its HTTPS certificate is not trusted ({err.reason.verify_message}); "
                        "pass --secure DIR to trust the lab CA DIR/ca.pem")
            return f"no study server answers /healthz ({err.reason})"
        except OSError as err:
            return f"no study server answers /healthz ({err})"

    def healthy(self) -> bool:
        return self.unhealthy() is None


class OwnStack:
    """Router (in this process), learner, robot_sim ``--sim logic``, cue_fusion and the server.

    The children are those of ``lunaa up``: the same command lines
    (``services/launch/children.py``) under the same
    :class:`~services.launch.supervisor.Supervisor`, here without restarts (a child that dies
    is an error of the simulation). Ready once every service's liveliness token is on the bus
    and the server answers ``/healthz``. Logs go to ``log_dir`` (a temporary directory by
    default, named in errors). With ``station`` the robot and the face feed serve that station
    only (a one-booth lab with stations).
    """

    def __init__(self, db: str, *, camera: bool = False, log_dir: str | None = None,
                 sim: str = "logic", station: str | None = None) -> None:
        from services.common import bus

        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="lunaa-simulate-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.endpoint = bus.free_tcp_endpoint()
        self.port = free_port()
        self.token = new_token()
        self.router = bus.open_router(self.endpoint)
        # simulated participants need no time to watch: robot_sim acts at once (no pace)
        env = {TOKEN_ENV: self.token, TOKEN_HANDED_OVER_ENV: "1",
               "LUNAA__ROBOT_SIM__CAMERA": "true" if camera else "false",
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}
        at = ["--station", station] if station else []  # the booth's services (the learner: any)
        children = [Child(name, [*service_argv(name, self.endpoint, sim=sim),
                                 *(at if name in ("robot_sim", "cue_fusion") else [])],
                          env=env, log_path=self.log_dir / f"{name}.log") for name in SERVICES]
        children.append(Child("serve", serve_argv(
            self.endpoint, db=db, host="127.0.0.1", port=self.port, log_level="warning"),
            env=env, log_path=self.log_dir / "serve.log"))
        self.supervisor = Supervisor(children, report=lambda _msg: None)
        self.live = LiveServices(self.router)
        self.api = Api(f"http://127.0.0.1:{self.port}", self.token)
        try:
            self.supervisor.start_all()
            wait_until(self._ready, START_TIMEOUT_S, "the study server and services",
                       interval=0.1, error=StackError)
        except BaseException:
            self.close()
            raise

    @property
    def children(self) -> list[Child]:
        return self.supervisor.children

    def _ready(self) -> bool:
        for c in self.supervisor.dead():
            assert c.process is not None
            raise StackError(f"{c.name} exited ({c.process.returncode}); log "
                             f"{c.log_path}:\n{c.output()[-1500:]}")
        return not self.live.missing(SERVICES) and self.api.healthy()

    @property
    def base_url(self) -> str:
        return self.api.base

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.live.close()
        with contextlib.suppress(Exception):
            self.supervisor.stop_all(10.0)
        time.sleep(0.1)
        with contextlib.suppress(Exception):
            self.router.close()
