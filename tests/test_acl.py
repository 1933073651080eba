"""The secure stack's ACL says who subscribes to what as the services themselves declare it.

Each node module declares the key expressions it subscribes to (``SUBSCRIBES``, built from
keys.py) and the topics it puts (``PUBLISHES``); services/secure.py makes the ACL from these
declarations. The declarations are checked against what each node really subscribes to: its
``main`` runs against a real Zenoh router whose admin space lists every subscription routed to
it, and each subscription of the node's session must be one its declaration allows (and each
declared key expression must be subscribed to). A node that comes to subscribe to a key its
declaration does not list fails here, not in a lab behind a deny-by-default router.
"""

from __future__ import annotations

import importlib
import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from services import secure
from services.common import bus
from services.common.settings import ZenohSettings, load_settings

NODES = ("learner", "robot_sim", "cue_fusion")


def _node_module(service: str) -> Any:
    return importlib.import_module(secure.NODE_MODULES[service])


@pytest.mark.parametrize("service", NODES)
def test_the_acl_is_made_of_each_nodes_declarations(service: str) -> None:
    node = _node_module(service)
    rules = {r["id"]: r for r in secure.acl({r: r for r in secure.ROLES})["rules"]}
    assert rules[f"{service}-sub"]["key_exprs"] == list(node.SUBSCRIBES)
    assert secure.SUBSCRIBES[service] == tuple(node.SUBSCRIBES)
    puts = rules[f"{service}-put"]["key_exprs"]
    for topic in node.PUBLISHES:  # every topic it puts, live and resent for the recorder
        assert f"lunaa/v1/*/{topic}" in puts and f"lunaa/v1/resend/*/{topic}" in puts
    assert len(puts) == 2 * len(node.PUBLISHES)


def test_the_acl_keys_are_those_of_the_wire_contract() -> None:
    assert secure.SUBSCRIBES["learner"] == ("lunaa/v1/*/*", "lunaa/v1/*/ack/learner.$*")
    assert secure.SUBSCRIBES["robot_sim"][-1] == "lunaa/v1/*/ack/robot_sim.$*"
    assert secure.SUBSCRIBES["cue_fusion"][0] == "lunaa/v1/*/advice$*"
    assert secure.TABLES == "lunaa/v1/*/tables"
    rules = {r["id"]: r for r in secure.acl({r: r for r in secure.ROLES})["rules"]}
    assert "lunaa/v1/*/ack/*" in rules["study_server-put"]["key_exprs"]


# --- what the nodes really subscribe to ------------------------------------------------------
class AdminRouter:
    """A Zenoh router with its admin space readable: ``@/<zid>/router/subscriber/<key>`` lists
    the sessions (clients) subscribed to each key expression routed to it. One per node: the
    admin space of zenoh 1.x stops answering once it lists a few dozen subscriptions."""

    def __init__(self) -> None:
        self.endpoint = bus.free_tcp_endpoint()
        conf = bus.zenoh_config(ZenohSettings(mode="router", connect=[], listen=[self.endpoint]))
        conf.insert_json5("adminspace", json.dumps({"enabled": True,
                                                    "permissions": {"read": True,
                                                                    "write": False}}))
        self.z = zenoh.open(conf)
        self.prefix = f"@/{self.z.info.zid()}/router/subscriber/"
        self.asker = bus.open_session(ZenohSettings(mode="client", connect=[self.endpoint]))

    def subscriptions(self, zid: str) -> set[str] | None:
        """The key expressions that session ``zid`` subscribes to, as the router has them;
        None if the admin space did not answer within 5 s (the caller asks again)."""
        out = set()
        replies = self.asker.get(self.prefix + "**", zenoh.handlers.FifoChannel(1024),
                                 timeout=3.0)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                reply = replies.try_recv()
            except zenoh.ZError:  # all replies in: the channel is closed
                return out
            if reply is None:
                time.sleep(0.01)
                continue
            if reply.ok is None:
                continue
            try:
                who = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            if zid in who.get("clients", ()):
                out.add(str(reply.ok.key_expr).removeprefix(self.prefix))
        return None

    def close(self) -> None:
        self.asker.close()
        self.z.close()


@pytest.fixture
def admin_router() -> Iterator[AdminRouter]:
    r = AdminRouter()
    try:
        yield r
    finally:
        r.close()


def _run_node(service: str, endpoint: str) -> tuple[Any, threading.Event, threading.Thread]:
    settings = load_settings(connect=[endpoint], mode="client",
                             robot_sim={"sim": "logic", "action_pace_s": 0})
    stop, ready = threading.Event(), threading.Event()
    holder: list[Any] = []

    def on_ready(node: Any) -> None:
        holder.append(node)
        ready.set()

    t = threading.Thread(target=_node_module(service).main, args=(settings, stop, on_ready),
                         daemon=True, name=f"acl-{service}")
    t.start()
    assert ready.wait(30), f"{service} did not start"
    return holder[0], stop, t


def _allowed(declared: tuple[str, ...], key: str) -> bool:
    return any(zenoh.KeyExpr(d).includes(zenoh.KeyExpr(key)) for d in declared)


def _wait_for(router: AdminRouter, zid: str, want: int) -> set[str]:
    """The node's subscriptions once at least ``want`` are routed (a declaration reaches the
    router a moment after ``declare_subscriber`` returns)."""
    from services.common.polling import wait_until

    seen: set[str] = set()

    def enough() -> bool:
        now = router.subscriptions(zid)
        if now is None:
            return False
        seen.clear()
        seen.update(now)
        return len(seen) >= want

    wait_until(enough, 30, f"{want} subscriptions of {zid} at the router")
    return seen


@pytest.mark.integration
@pytest.mark.parametrize("service", NODES)
def test_each_node_subscribes_to_what_it_declares_and_nothing_else(
        service: str, admin_router: AdminRouter) -> None:
    declared = tuple(_node_module(service).SUBSCRIBES)
    node, stop, thread = _run_node(service, admin_router.endpoint)
    try:
        zid = str(node.z.info.zid())
        subscribed = _wait_for(admin_router, zid, len(declared))
        undeclared = {k for k in subscribed if not _allowed(declared, k)}
        assert not undeclared, (f"{service} subscribes to {sorted(undeclared)}, which its "
                                f"SUBSCRIBES {declared} does not list (the ACL would refuse it)")
        for d in declared:  # and nothing declared that it does not subscribe to
            assert any(_allowed((d,), k) for k in subscribed), (d, sorted(subscribed))
        # the control: a subscription the declaration does not list is seen as such
        extra = node.z.declare_subscriber("lunaa/v1/*/episode/x", lambda _s: None)
        try:
            more = _wait_for(admin_router, zid, len(subscribed) + 1)
            assert {k for k in more if not _allowed(declared, k)} == {"lunaa/v1/*/episode/x"}
        finally:
            extra.undeclare()
    finally:
        stop.set()
        thread.join(10)
