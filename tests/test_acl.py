"""The secure stack's ACL says who subscribes to what as the services themselves declare it.

Each node module declares the key expressions it subscribes to (``SUBSCRIBES``, built from
keys.py) and the topics it puts (``PUBLISHES``); services/secure.py makes the ACL from these
declarations, and these tests check it is made of them and nothing else. That the nodes really
subscribe to what they declare is checked by running them behind the deny-by-default router
(tests/integration/test_secure*.py): a subscription the ACL does not allow gets no message.
(A check that read each node's subscriptions from a router's admin space was taken out: the
admin space of zenoh 1.x stops answering, and a client session's close then hung the run.)
"""

from __future__ import annotations

import importlib
from typing import Any

import pytest

from services import secure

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
    assert secure.SUBSCRIBES["learner"] == (
        "lunaa/v1/*/*", "lunaa/v1/*/ack/learner.$*")
    assert secure.SUBSCRIBES["robot_sim"][-1] == "lunaa/v1/*/ack/robot_sim.$*"
    assert secure.SUBSCRIBES["cue_fusion"][0] == "lunaa/v1/*/advice$*"
    assert secure.TABLES == "lunaa/v1/*/tables"
    rules = {r["id"]: r for r in secure.acl({r: r for r in secure.ROLES})["rules"]}
    assert "lunaa/v1/*/ack/*" in rules["study_server-put"]["key_exprs"]
