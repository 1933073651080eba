"""Experimenter REST: the protocol files with their instructions and rules."""

from __future__ import annotations

from fastapi import APIRouter

from services.study_server import protocol_catalog
from services.study_server.deps import Experimenter, SettingsDep
from services.study_server.schemas import ProtocolPublic

router = APIRouter(prefix="/api/protocols", tags=["protocols"], dependencies=[Experimenter])


@router.get("", response_model=list[ProtocolPublic])
def list_protocols(settings: SettingsDep) -> list[ProtocolPublic]:
    return protocol_catalog.list_all(settings.protocol_dir)
