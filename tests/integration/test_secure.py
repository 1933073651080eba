"""``lunaa secure init`` and what it switches on, against the real router and the real server.

- the directory: modes, certificates (SANs, chain), refusal to overwrite;
- ``lunaa router --secure``: plain TCP, TLS without credentials and a wrong password are each
  refused, while the role's own config is served (the positive control);
- the access-control list: a role's forbidden put, subscription or liveliness token never
  reaches anyone, while its allowed ones do (each negative is sent *before* a positive on the
  same session and link, and asserted once the positive arrived: Zenoh keeps one link's order);
- ``lunaa serve --secure``: HTTPS verified against the lab CA; plain HTTP gets no HTTP answer.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import ssl
import stat
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services import secure
from services.common import bus
from services.common.polling import free_port, wait_until
from services.common.settings import ZenohSettings

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
TOKEN = "secure-test-token-0123456789"


# --- the directory ----------------------------------------------------------------------------
def test_init_writes_owner_only_files_and_refuses_a_second_run(tmp_path: Path) -> None:
    d = tmp_path / "lab"
    out = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(d),
                          "--hosts", "labpc.local,10.0.0.5"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    digest = hashlib.sha256(ssl.PEM_cert_to_DER_cert((d / "ca.pem").read_text())).hexdigest()
    assert ":".join(digest[i:i + 2] for i in range(0, 64, 2)).upper() in out.stdout  # to check
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    written = sorted(p.name for p in d.iterdir())
    assert written == sorted(p.name for p in secure.files(d))
    assert {"learner.json5", "robot_sim.json5", "cue_fusion.json5", "study_server.json5",
            "router.json5", "ca.pem"} <= set(written)
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p.name
    before = (d / "credentials.txt").read_text()
    again = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(d)],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--force" in again.stderr
    assert (d / "credentials.txt").read_text() == before  # untouched
    secure.init(d, force=True)
    assert (d / "credentials.txt").read_text() != before  # rotated


def test_certificates_name_the_hosts_and_chain_to_the_ca(tmp_path: Path) -> None:
    from cryptography import x509

    d = secure.init(tmp_path / "lab", ["labpc.local", "10.0.0.5"])
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for name in ("router-cert.pem", "https-cert.pem"):
        cert = x509.load_pem_x509_certificate((d / name).read_bytes())
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"labpc.local", "localhost"}
        assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == \
            {"10.0.0.5", "127.0.0.1"}
    creds = dict(line.split(":", 1) for line in (d / "credentials.txt").read_text().split())
    assert sorted(creds) == sorted(secure.ROLES) and len(set(creds.values())) == 6
    learner = json.loads((d / "learner.json5").read_text())
    assert learner["connect"]["endpoints"] == ["tls/labpc.local:7447"]
    assert learner["transport"]["auth"]["usrpwd"] == {"user": "learner",
                                                      "password": creds["learner"]}
    router = json.loads((d / "router.json5").read_text())
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert router["access_control"]["default_permission"] == "deny"


def test_secure_flags_refuse_what_would_not_be_secured(tmp_path: Path) -> None:
    d = secure.init(tmp_path / "lab")

    def lunaa(*argv: str) -> str:
        out = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=tmp_path,
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out
        return out.stderr

    assert "tls/<host>:<port>" in lunaa("up", "--secure", str(d), "--listen",
                                         f"tcp/127.0.0.1:{free_port()}", "--no-server")
    assert "give one" in lunaa("service", "learner", "--secure", str(d), "--zenoh-config",
                               str(d / "learner.json5"))
    assert "lunaa secure init" in lunaa("serve", "--secure", str(tmp_path / "nowhere"))
    (d / "play.json5").unlink()  # a directory from before the play role: rotate to get it
    assert f"lunaa secure init {d} --force" in lunaa("play", "--db", "x.db", "--session", "s-1",
                                                     "--secure", str(d))


def test_the_acl_puts_are_protocol_md_who_speaks_table() -> None:
    """Each role's puts are the topics docs/PROTOCOL.md §2 says it publishes (the tablet's
    advice and the experimenter's control go out through the study server, the OpenFace
    adapter runs inside cue_fusion; `tables` is a query, not a put)."""
    import re

    speaker = {"study server / experimenter": "study_server", "tablet": "study_server",
               "robot": "robot_sim", "learner": "learner", "cue_fusion": "cue_fusion",
               "OpenFace adapter": "cue_fusion", "recorder": "study_server"}
    table: dict[str, set[str]] = {}
    text = (ROOT / "docs" / "PROTOCOL.md").read_text()
    for topic, by in re.findall(r"^\| `(\w+)` \| ([^|]+?) \| `\w+` \|", text, flags=re.M):
        if topic != "tables":
            for who in by.split(","):
                table.setdefault(speaker[who.strip()], set()).add(topic)
    assert table == {role: set(puts) for role, puts in secure.PUTS.items()}


# --- the secured router -----------------------------------------------------------------------
class Lab:
    """A ``lunaa secure init`` directory and ``lunaa router --secure`` on a free TLS port."""

    def __init__(self, tmp: Path) -> None:
        self.dir = secure.init(tmp / "lab")
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.log = tmp / "router.log"
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "router", "--secure", str(self.dir),
                 "--listen", self.endpoint], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wait_until(lambda: "ready" in self.log.read_text() or self.proc.poll() is not None, 30,
                   "the secured router")
        assert self.proc.poll() is None, self.log.read_text()

    def settings(self, role: str, config: Path | None = None) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[self.endpoint], open_timeout_s=0,
                             config_file=config or self.dir / f"{role}.json5")

    def session(self, role: str) -> zenoh.Session:
        return bus.open_session(self.settings(role))

    def session_with(self, config: Path) -> zenoh.Session:
        return bus.open_session(self.settings("", config))

    def variant(self, role: str, tmp: Path, edit: Any) -> Path:
        """``role``'s config with ``edit(config_dict)`` applied, as a new file in ``tmp`` (the
        file holds the lab's CA itself, so only the edit differs)."""
        conf = json.loads((self.dir / f"{role}.json5").read_text())
        edit(conf)
        path = tmp / f"{role}-variant.json5"
        path.write_text(json.dumps(conf))
        return path

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    lab = Lab(tmp_path_factory.mktemp("secure"))
    try:
        yield lab
    finally:
        lab.close()


def _refused(settings: ZenohSettings) -> str:
    with pytest.raises(ConnectionError) as err:
        bus.open_session(settings).close()
    return str(err.value)


def test_plain_tcp_missing_and_wrong_credentials_are_refused(lab: Lab, tmp_path: Path) -> None:
    lab.session("learner").close()  # the positive control: the role's own file is served
    port = lab.endpoint.rsplit(":", 1)[1]
    assert "tcp/127.0.0.1" in _refused(ZenohSettings(
        mode="client", connect=[f"tcp/127.0.0.1:{port}"], open_timeout_s=0))

    def no_auth(c: dict[str, Any]) -> None:
        del c["transport"]["auth"]

    def wrong_password(c: dict[str, Any]) -> None:
        c["transport"]["auth"]["usrpwd"]["password"] += "x"

    def other_users_name(c: dict[str, Any]) -> None:  # learner's password, robot_sim's name
        c["transport"]["auth"]["usrpwd"]["user"] = "robot_sim"

    def no_ca(c: dict[str, Any]) -> None:  # TLS that does not trust the lab CA
        del c["transport"]["link"]["tls"]["root_ca_certificate_base64"]

    def unchanged(c: dict[str, Any]) -> None:
        pass

    # the control of the controls: a variant with nothing edited is served
    lab.session_with(lab.variant("learner", tmp_path, unchanged)).close()
    for edit in (no_auth, wrong_password, other_users_name, no_ca):
        assert "tls/127.0.0.1" in _refused(lab.settings(
            "learner", lab.variant("learner", tmp_path, edit))), edit.__name__


PLAIN_ZENOH_CLIENT = """
import json, sys
import zenoh
conf = zenoh.Config.from_file(sys.argv[1])
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[2]]))
with zenoh.open(conf) as z:
    z.put("lunaa/v1/s-portable/state", b"{}")  # allowed to robot_sim; the session is served
    print("connected", z.info.zid())
"""


def test_a_role_file_alone_works_with_plain_zenoh_from_another_directory(
        lab: Lab, tmp_path: Path) -> None:
    """What a lab's own program gets (a robot node written from docs/PROTOCOL.md §9, a C or
    Rust client, Zenoh's tools): the role file alone, opened by plain zenoh-python (no lunaa
    code resolving paths) in another working directory, connects to the TLS router; the CA it
    trusts is the one inside the file."""
    import shutil

    host_b = tmp_path / "host-b"
    host_b.mkdir()
    shutil.copy(lab.dir / "robot_sim.json5", host_b / "robot_sim.json5")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(config: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-c", PLAIN_ZENOH_CLIENT, str(config),
                               lab.endpoint], cwd=elsewhere, capture_output=True, text=True,
                              timeout=60, env={k: v for k, v in os.environ.items()
                                               if k != "PYTHONPATH"})

    ok = run(host_b / "robot_sim.json5")
    assert ok.returncode == 0 and ok.stdout.startswith("connected"), ok.stderr[-2000:]
    conf = json.loads((host_b / "robot_sim.json5").read_text())
    tls = conf["transport"]["link"]["tls"]
    assert set(tls) >= {"root_ca_certificate_base64"} and "root_ca_certificate" not in tls
    # the control: the same file trusting another CA is refused, so the inline CA is what counts
    other = secure.init(tmp_path / "other-lab")
    tls["root_ca_certificate_base64"] = json.loads((other / "robot_sim.json5").read_text())[
        "transport"]["link"]["tls"]["root_ca_certificate_base64"]
    (host_b / "other-ca.json5").write_text(json.dumps(conf))
    refused = run(host_b / "other-ca.json5")
    assert refused.returncode != 0 and "connected" not in refused.stdout


def test_a_router_at_an_address_its_certificate_does_not_name_is_refused(
        lab: Lab, tmp_path: Path) -> None:
    """The same router (certificate for localhost and 127.0.0.1) listening on 127.0.0.2: the
    client refuses it by name, and is served once name checking is off (so the name is why)."""
    endpoint = f"tls/127.0.0.2:{free_port('127.0.0.2')}"
    router = bus.open_router(endpoint, config_file=lab.dir / "router.json5")
    try:
        def at(config: Path) -> ZenohSettings:
            return ZenohSettings(mode="client", connect=[endpoint], open_timeout_s=0,
                                 config_file=config)

        assert "tls/127.0.0.2" in _refused(at(lab.dir / "learner.json5"))

        def no_name_check(c: dict[str, Any]) -> None:
            c["transport"]["link"]["tls"]["verify_name_on_connect"] = False

        with bus.open_session(at(lab.variant("learner", tmp_path, no_name_check))):
            pass
    finally:
        router.close()


class Seen:
    """Samples of one subscriber, with a condition to wait on."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.keys.append(f"{sample.kind}:{sample.key_expr}")
            self.cond.notify_all()

    def wait_for(self, key: str, kind: str = "SampleKind.PUT") -> list[str]:
        with self.cond:
            assert self.cond.wait_for(lambda: f"{kind}:{key}" in self.keys, 20), self.keys
            return list(self.keys)


@pytest.mark.parametrize(("role", "forbidden", "allowed"), [
    ("cue_fusion", "s-acl/action", "s-acl/certainty"),
    ("learner", "s-acl/advice", "s-acl/action"),
    ("robot_sim", "s-acl/control", "s-acl/state"),
    ("study_server", "s-acl/state", "s-acl/advice"),
    # lunaa play: any topic, but only into a replay session, never a live one
    ("play", "s-acl/advice", "play-acl/advice"),
    ("play", "s-acl/control", "play-acl/control"),
    # lunaa simulate: the synthetic faces, nothing else
    ("simulate", "s-acl/action", "s-acl/face_aus"),
])
def test_a_roles_forbidden_put_never_arrives_its_allowed_put_does(
        lab: Lab, role: str, forbidden: str, allowed: str) -> None:
    seen = Seen()
    with lab.session("study_server") as recorder, lab.session(role) as z:
        sub = recorder.declare_subscriber("lunaa/v1/**", seen)
        bus.wait_matched(z, f"lunaa/v1/{allowed}")
        z.put(f"lunaa/v1/{forbidden}", b"{}")
        z.put(f"lunaa/v1/{allowed}", b"{}")
        keys = seen.wait_for(f"lunaa/v1/{allowed}")
        sub.undeclare()
    assert f"SampleKind.PUT:lunaa/v1/{forbidden}" not in keys


def test_only_the_recorder_subscribes_to_everything(lab: Lab) -> None:
    """robot_sim's subscription to every topic is refused, its own topic's works: the study
    server sends `advice` (only the wide subscription matches it), then `control`."""
    wide, narrow = Seen(), Seen()
    with lab.session("robot_sim") as robot, lab.session("study_server") as server:
        subs = [robot.declare_subscriber("lunaa/v1/**", wide),
                robot.declare_subscriber("lunaa/v1/*/control", narrow)]
        bus.wait_matched(server, "lunaa/v1/s-sub/control")
        server.put("lunaa/v1/s-sub/advice", b"{}")
        server.put("lunaa/v1/s-sub/control", b"{}")
        narrow.wait_for("lunaa/v1/s-sub/control")
        # the wide subscription never reached the router, so the advice was never routed to
        # robot_sim (a sample that does arrive is handed to every matching local subscriber)
        assert "SampleKind.PUT:lunaa/v1/s-sub/advice" not in wide.keys + narrow.keys
        for s in subs:
            s.undeclare()


def test_a_service_hears_only_its_own_acks(lab: Lab) -> None:
    """robot_sim may subscribe to the acks of its own producers (``robot_sim.<instance>.<boot>``,
    as its outbox does), not to the learner's: the recorder acks both, robot_sim's arrives, the
    learner's (sent first) never does."""
    from services.common.keys import ack_wildcard, build_ack_key

    own, other = "robot_sim.booth-1.0a1b2c3d", "learner.default.0a1b2c3d"
    mine, theirs = Seen(), Seen()
    with lab.session("robot_sim") as robot, lab.session("study_server") as server:
        subs = [robot.declare_subscriber(ack_wildcard(other), theirs),
                robot.declare_subscriber(ack_wildcard(own), mine)]
        bus.wait_matched(server, build_ack_key("s-ack", own))
        server.put(build_ack_key("s-ack", other), b"{}")
        server.put(build_ack_key("s-ack", own), b"{}")
        mine.wait_for(build_ack_key("s-ack", own))
        assert theirs.keys == [] and mine.keys == [f"SampleKind.PUT:{build_ack_key('s-ack', own)}"]
        for s in subs:
            s.undeclare()


def test_a_role_cannot_hold_another_roles_liveliness_token(lab: Lab) -> None:
    seen = Seen()
    with lab.session("study_server") as watcher, lab.session("learner") as z:
        # history: the tokens may reach the router before this subscriber does
        sub = watcher.liveliness().declare_subscriber("lunaa/v1/services/**", seen, history=True)
        fake = z.liveliness().declare_token("lunaa/v1/services/robot_sim/fake")
        own = z.liveliness().declare_token("lunaa/v1/services/learner/real")
        keys = seen.wait_for("lunaa/v1/services/learner/real")
        assert "SampleKind.PUT:lunaa/v1/services/robot_sim/fake" not in keys
        for x in (own, fake, sub):
            x.undeclare()
    # station tokens likewise: robot_sim may say it serves booth-1, the learner may not say
    # so in robot_sim's name (nor in its own: a learner serves no station). The
    # learner's own service token, declared after the fake on the same link, shows the router
    # has dealt with the fake; the router's answer then lists the station tokens it holds.
    with lab.session("study_server") as watcher, lab.session("learner") as z, \
            lab.session("robot_sim") as robot:
        own = robot.liveliness().declare_token("lunaa/v1/stations/booth-1/robot_sim/real")
        fake = z.liveliness().declare_token("lunaa/v1/stations/booth-1/robot_sim/fake")
        fake2 = z.liveliness().declare_token("lunaa/v1/stations/booth-1/learner/fake")
        marker = z.liveliness().declare_token("lunaa/v1/services/learner/marker")
        wait_until(lambda: bus.alive(watcher, "lunaa/v1/services/learner/marker", 1.0), 20,
                   "the learner's marker token")
        wait_until(lambda: bus.alive(watcher, "lunaa/v1/stations/**", 1.0), 20,
                   "robot_sim's station token")
        assert bus.alive(watcher, "lunaa/v1/stations/**", 1.0) == [
            "lunaa/v1/stations/booth-1/robot_sim/real"]
        for x in (own, marker, fake, fake2):
            x.undeclare()


def test_the_study_server_queries_the_learners_tables(lab: Lab) -> None:
    with lab.session("learner") as learner, lab.session("study_server") as server:
        q = learner.declare_queryable("lunaa/v1/*/tables",
                                      lambda query: query.reply(str(query.key_expr), b"tables"))
        got = wait_until(lambda: [r.ok.payload.to_bytes() for r in
                                  server.get("lunaa/v1/s-q/tables", timeout=2) if r.ok], 20,
                         "a reply to the tables query")
        assert got == [b"tables"]
        q.undeclare()


# --- the commands: lunaa play and lunaa simulate ----------------------------------------------
def test_play_secure_replays_into_a_replay_session_only(lab: Lab, tmp_path: Path) -> None:
    """``lunaa play --secure DIR`` loads play.json5: the recorder (the study server's role)
    receives every replayed event under a fresh play-... id; a target that is not a replay
    session is refused before anything is published (the access list would drop it)."""
    from services.common.keys import ALL_SESSIONS_WILDCARD
    from tests.play.recording import SID, record_session

    db = tmp_path / "study.db"
    record_session(db)
    got: list[str] = []
    lock = threading.Lock()

    def on(key: Any, _msg: Any) -> None:
        with lock:
            got.append(key.session_id)

    tokens: list[str] = []

    def token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with lock:
                tokens.append(str(sample.key_expr))

    with lab.session("study_server") as recorder:
        rejects = bus.RejectCounter("test")
        _sub = bus.subscribe(recorder, ALL_SESSIONS_WILDCARD, on, rejects)
        # the study server sees a running play's token (its audience: the dashboard's list)
        _plays = recorder.liveliness().declare_subscriber("lunaa/v1/plays/**", token)
        with lab.session("play") as probe:  # the router knows the recorder's subscriber
            bus.wait_matched(probe, f"lunaa/v1/{secure.REPLAY_PREFIX}probe/state")

        def play(*extra: str, config: tuple[str, str] = ("--secure", str(lab.dir))
                 ) -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                [sys.executable, "-m", "services.cli", "play", "--db", str(db), "--session",
                 SID, *config, "--connect", lab.endpoint, "--speed", "0", *extra], cwd=ROOT,
                capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)

        done = play()
        assert done.returncode == 0 and "published 9 events" in done.stderr, done.stderr
        wait_until(lambda: len(got) >= 9, 20, "the 9 replayed events at the recorder")
        with lock:
            assert len(set(got)) == 1 and got[0].startswith(secure.REPLAY_PREFIX)
        wait_until(lambda: tokens, 10, "the play's token at the study server")
        with lock:
            assert tokens[0] == f"lunaa/v1/plays/{got[0]}/ex1a/{SID}", tokens
        # --zenoh-config FILE loads the same file by name
        done = play(config=("--zenoh-config", str(lab.dir / "play.json5")))
        assert done.returncode == 0 and "published 9 events" in done.stderr, done.stderr
        wait_until(lambda: len(got) >= 18, 20, "the second replay at the recorder")
        with lock:
            assert len(set(got)) == 2 and all(s.startswith(secure.REPLAY_PREFIX) for s in got)
        refused = play("--as-session", "s-live")
        assert refused.returncode == 2 and "play-" in refused.stderr, refused
        assert "published" not in refused.stderr
    assert rejects.total == 0


class SecureUp:
    """``lunaa up --secure DIR`` (logic robot, no pacing) on free ports, as a lab runs it."""

    def __init__(self, tmp: Path) -> None:
        self.dir = secure.init(tmp / "lab")
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.port = free_port()
        self.db = tmp / "study.db"
        self.log = tmp / "up.log"
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "up", "--secure", str(self.dir),
                 "--sim", "logic", "--listen", self.endpoint, "--port", str(self.port),
                 "--db", str(self.db)], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA_EXPERIMENTER_TOKEN": TOKEN,
                     "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"})
        wait_until(lambda: "[up] ready" in self.log.read_text() or self.proc.poll() is not None,
                   90, "lunaa up --secure ready", interval=0.2)
        assert self.proc.poll() is None, self.log.read_text()

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def test_simulate_secure_runs_a_session_against_the_secured_lab(tmp_path: Path) -> None:
    """``lunaa simulate --server https://... --secure DIR``: REST and the tablet's wss trust
    the lab CA, the faces go out with simulate.json5 and are recorded; without --secure the
    lab's certificate is refused in one line."""
    import sqlite3

    up = SecureUp(tmp_path)
    try:
        def simulate(*extra: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                [sys.executable, "-m", "services.cli", "simulate", "--protocol", "ex1a",
                 "--participants", "1", "--speed", "fast", "--server",
                 f"https://127.0.0.1:{up.port}", "--token", TOKEN, *extra], cwd=ROOT,
                capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)

        untrusted = simulate()
        assert untrusted.returncode == 2, untrusted
        assert "not trusted" in untrusted.stderr and "--secure" in untrusted.stderr
        out = tmp_path / "sim.json"
        done = simulate("--secure", str(up.dir), "--connect", up.endpoint, "--json", str(out))
        assert done.returncode == 0, done.stderr[-3000:]
        (session,) = json.loads(out.read_text())["sessions"]
        assert session["advice"] > 0 and session["face_frames"] > 0 and not session["errors"]
        con = sqlite3.connect(up.db)
        try:
            topics = dict(con.execute("SELECT topic, COUNT(*) FROM events WHERE session_id = ? "
                                      "GROUP BY topic", (session["session_id"],)).fetchall())
        finally:
            con.close()
        assert topics.get("advice") == session["advice"]
        assert topics.get("face_aus", 0) > 0, topics  # the simulate credential's puts arrived
    finally:
        up.close()


# --- HTTPS ------------------------------------------------------------------------------------
def test_serve_secure_speaks_https_only(lab: Lab, tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "serve", "--secure", str(lab.dir),
             "--connect", lab.endpoint, "--db", str(tmp_path / "s.db"), "--port", str(port),
             "--log-level", "warning"], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA_EXPERIMENTER_TOKEN": TOKEN})
    try:
        ca = ssl.create_default_context(cafile=str(lab.dir / "ca.pem"))

        def healthy() -> bool:
            assert proc.poll() is None, log.read_text()
            try:
                with urllib.request.urlopen(f"https://localhost:{port}/healthz", timeout=2,
                                            context=ca) as r:
                    return bool(r.status == 200)
            except OSError:
                return False

        wait_until(healthy, 40, "the HTTPS study server", interval=0.2)
        assert "https://127.0.0.1" in log.read_text()
        # the certificate is the lab's: a client trusting only the system CAs refuses it
        with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
            urllib.request.urlopen(f"https://127.0.0.1:{port}/healthz", timeout=5,
                                   context=ssl.create_default_context())
        # plain HTTP to the HTTPS port: the connection ends without an HTTP answer
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            answer = b""
            while chunk := s.recv(4096):
                answer += chunk
        assert not answer.startswith(b"HTTP/") and b"ok" not in answer, answer[:200]
    finally:
        proc.terminate()
        proc.wait(15)
