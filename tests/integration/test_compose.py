"""docker-compose.yml: a Zenoh router, the study server and one container per service, each a real
`lunaa` command (checked statically: each command parses with our CLI parser)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from services.launch.cli import SERVICES

ROOT = Path(__file__).resolve().parents[2]
SERVER = "study_server"
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _router(compose: dict) -> tuple[str, dict]:
    routers = [(n, s) for n, s in compose["services"].items()
               if str(s.get("image", "")).split(":")[0] == "eclipse/zenoh"]
    assert len(routers) == 1, f"expected one eclipse/zenoh router, got {[n for n, _ in routers]}"
    return routers[0]


def test_router_uses_the_official_image_and_listens_on_7447(compose: dict) -> None:
    name, router = _router(compose)
    cmd = router.get("command", [])
    cmd = cmd.split() if isinstance(cmd, str) else cmd
    assert "--listen" in cmd
    assert cmd[cmd.index("--listen") + 1].endswith(":7447")
    assert "build" not in router


def test_one_service_per_lunaa_service(compose: dict) -> None:
    router_name, _ = _router(compose)
    others = set(compose["services"]) - {router_name}
    assert others == set(SERVICES) | {SERVER}


def _connects_to_the_router(compose: dict, name: str, connect: list[str] | None) -> None:
    router_name, _ = _router(compose)
    assert connect, f"{name} does not --connect"
    for endpoint in connect:
        m = re.fullmatch(r"tcp/([^:]+):(\d+)", endpoint)
        assert m, f"{name}: endpoint {endpoint!r} is not tcp/<host>:<port>"
        assert m.group(1) == router_name
        assert m.group(2) == "7447"
    svc = compose["services"][name]
    deps = svc.get("depends_on", [])
    assert router_name in (deps if isinstance(deps, list) else list(deps))
    # multicast scouting stays off in containers (settings read LUNAA__ZENOH__...)
    env = svc.get("environment", {})
    assert str(env.get("LUNAA__ZENOH__MULTICAST_SCOUTING", "false")).lower() == "false"


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_command_parses_and_connects_to_the_router(compose: dict, name: str) -> None:
    router_name, _ = _router(compose)
    svc = compose["services"][name]
    cmd = svc["command"]
    assert isinstance(cmd, list), "exec-form command, no shell in between"
    args = build_parser().parse_args(cmd)
    assert args.command == "service"
    assert args.name == name
    _connects_to_the_router(compose, name, args.connect)


def test_study_server_parses_keeps_its_database_in_a_volume_and_its_token_in_an_env_file(
        compose: dict) -> None:
    svc = compose["services"][SERVER]
    cmd = svc["command"]
    assert isinstance(cmd, list), "exec-form command, no shell in between"
    args = build_parser().parse_args(cmd)
    assert args.command == "serve" and args.mode == "client"
    _connects_to_the_router(compose, SERVER, args.connect)
    assert args.host == "0.0.0.0", "the server must listen beyond the container"
    assert any(str(p).split(":")[-1] == str(args.port) for p in svc.get("ports", [])), \
        f"port {args.port} not published: {svc.get('ports')}"
    # the database is a file inside a named volume declared at the top level
    mounts = dict(str(v).split(":")[:2] for v in svc.get("volumes", []))
    named = {src: dst for src, dst in mounts.items() if not src.startswith((".", "/", "~"))}
    assert named, f"{SERVER} has no named volume: {svc.get('volumes')}"
    assert set(named) <= set(compose.get("volumes") or {}), "volume not declared at the top"
    db = Path(args.db)
    assert "://" not in args.db and db.is_absolute()
    assert any(db.is_relative_to(dst) for dst in named.values()), \
        f"--db {args.db} is not inside a volume ({named})"
    # the token comes from an env file, which the repository ships as an example
    env_files = svc.get("env_file", [])
    env_files = [env_files] if isinstance(env_files, str) else env_files
    assert env_files, f"{SERVER} has no env_file"
    for f in env_files:
        path = f if isinstance(f, str) else f["path"]
        example = ROOT / f"{path}.example"
        assert example.is_file(), f"no {example.name} to copy to {path}"
        assert re.search(r"^LUNAA_EXPERIMENTER_TOKEN=", example.read_text(), flags=re.M)
        assert path in (ROOT / ".gitignore").read_text().split(), f"{path} is not ignored"
    assert "LUNAA_EXPERIMENTER_TOKEN" not in svc.get("environment", {})


def test_one_build_context_with_a_lunaa_entrypoint(compose: dict) -> None:
    contexts = set()
    for name in [*SERVICES, SERVER]:
        build = compose["services"][name]["build"]
        context = build if isinstance(build, str) else build.get("context", ".")
        dockerfile = "Dockerfile" if isinstance(build, str) else build.get("dockerfile",
                                                                           "Dockerfile")
        contexts.add((context, dockerfile))
    assert len(contexts) == 1, f"services build from several images: {contexts}"
    context, dockerfile = contexts.pop()
    path = ROOT / context / dockerfile
    assert path.is_file()
    text = path.read_text()
    entry = [ln for ln in text.splitlines() if ln.strip().upper().startswith("ENTRYPOINT")]
    assert entry and re.search(r'ENTRYPOINT\s*\[\s*"lunaa"\s*\]', entry[-1]), entry
    # every directory the Dockerfile copies exists, and the wheel's packages are copied
    for line in re.findall(r"^COPY\s+(.+)$", text, flags=re.M):
        for part in line.split()[:-1]:  # the last word is the destination
            assert (ROOT / context / part).exists(), f"Dockerfile copies missing {part}"
    assert re.search(r"^COPY\s+services\b", text, flags=re.M)
    assert re.search(r"^COPY\s+web_tablet\b", text, flags=re.M), "the pages are not copied"


# --- docker-compose.secure.yml: the same topology, secured (docs/SECURITY.md) -----------------
SECURE_DIR = "/secure"


@pytest.fixture(scope="module")
def secure_compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())


def _mounts_the_secure_dir(name: str, svc: dict) -> None:
    vols = [str(v) for v in svc.get("volumes", [])]
    mine = [v for v in vols if v.split(":")[0].startswith("${LUNAA_SECURE_DIR")]
    assert mine, f"{name} does not mount the secure directory: {vols}"
    src, dst, mode = mine[0].rsplit(":", 2)
    assert dst == SECURE_DIR and mode == "ro", mine[0]


def test_secure_variant_overrides_every_service_of_the_base(compose: dict,
                                                            secure_compose: dict) -> None:
    assert set(secure_compose["services"]) == set(compose["services"])
    router_name, _ = _router(compose)
    router = secure_compose["services"][router_name]
    assert router["command"] == ["-c", f"{SECURE_DIR}/router.json5"]
    # the router config names its files relative to itself: zenohd must run beside them
    assert router["working_dir"] == SECURE_DIR
    _mounts_the_secure_dir(router_name, router)


@pytest.mark.parametrize("name", [*sorted(SERVICES), SERVER])
def test_secure_variant_runs_each_lunaa_command_with_secure(compose: dict, secure_compose: dict,
                                                            name: str) -> None:
    router_name, _ = _router(compose)
    svc = secure_compose["services"][name]
    args = build_parser().parse_args(svc["command"])
    assert args.secure == SECURE_DIR
    assert args.connect == [f"tls/{router_name}:7447"]
    if name == SERVER:
        base = build_parser().parse_args(compose["services"][SERVER]["command"])
        assert (args.host, args.port, args.db) == (base.host, base.port, base.db)
        assert "https://" in " ".join(svc["healthcheck"]["test"])
        # the database volume is kept (compose merges volumes by target; listed for clarity)
        assert any(str(v).startswith("lunaa-data:") for v in svc["volumes"])
    else:
        assert args.name == name
    _mounts_the_secure_dir(name, svc)
