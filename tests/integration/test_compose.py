"""docker-compose.yml: a Zenoh router and one container per service, each a real `lunaa` command."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from services.service_cli import SERVICES

ROOT = Path(__file__).resolve().parents[2]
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
    assert others == set(SERVICES)


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_command_parses_and_connects_to_the_router(compose: dict, name: str) -> None:
    router_name, _ = _router(compose)
    svc = compose["services"][name]
    cmd = svc["command"]
    assert isinstance(cmd, list), "exec-form command, no shell in between"
    args = build_parser().parse_args(cmd)
    assert args.command == "service"
    assert args.name == name
    assert args.connect, f"{name} does not --connect"
    for endpoint in args.connect:
        m = re.fullmatch(r"tcp/([^:]+):(\d+)", endpoint)
        assert m, f"{name}: endpoint {endpoint!r} is not tcp/<host>:<port>"
        assert m.group(1) == router_name
        assert m.group(2) == "7447"
    deps = svc.get("depends_on", [])
    assert router_name in (deps if isinstance(deps, list) else list(deps))
    # multicast scouting stays off in containers (settings read LUNAA__ZENOH__...)
    env = svc.get("environment", {})
    assert str(env.get("LUNAA__ZENOH__MULTICAST_SCOUTING", "false")).lower() == "false"


def test_one_build_context_with_a_lunaa_entrypoint(compose: dict) -> None:
    contexts = set()
    for name in SERVICES:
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
