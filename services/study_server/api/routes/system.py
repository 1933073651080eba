"""Experimenter REST: what the server sees of the study network (services alive, recorder)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from services.common import bus
from services.common.keys import liveliness_wildcard, parse_liveliness_key
from services.study_server.deps import BridgeDep, Experimenter

router = APIRouter(prefix="/api/system", tags=["system"], dependencies=[Experimenter])


@router.get("")
def system(bridge: BridgeDep, request: Request) -> dict[str, Any]:
    """Services with a liveliness token, the recorder's counters, messages the server refused."""
    services: dict[str, list[str]] = {}
    for key in bus.alive(bridge.z, liveliness_wildcard(), 0.5):
        token = parse_liveliness_key(key)
        services.setdefault(token.service, []).append(token.instance)
    rec = bridge.recorder
    resender = getattr(request.app.state, "start_resender", None)
    return {"services": services, "recorder": rec.stats if rec is not None else None,
            "rejected": bridge.rejects.counts,
            "starts": None if resender is None else {**resender.counts,
                                                     "waiting": resender.waiting}}
