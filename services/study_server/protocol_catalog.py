"""The study server's view of the protocol files (services.protocols): names and tablet rules."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from services.study_server.schemas import ProtocolPublic

if TYPE_CHECKING:
    from services.protocols import Protocol


def public(protocol: Protocol, name: str | None = None) -> ProtocolPublic:
    """Name, instructions, feedback and rejection rules of one loaded protocol."""
    return ProtocolPublic(
        name=name or protocol.name, title=protocol.title, description=protocol.description,
        instructions=protocol.instructions, feedback=protocol.feedback_after_episode,
        may_reject=protocol.may_reject_advice, default_variant=protocol.default_variant,
        detail=protocol.model_dump(mode="json"))


def load(name: str, protocol_dir: Path | None) -> ProtocolPublic:
    """One protocol by name (never a path); LookupError if unknown, ValueError if invalid."""
    from services.protocols import list_protocols, load_protocol

    known = list_protocols(protocol_dir)
    if name not in known:
        raise LookupError(f"unknown protocol {name!r}; known: {', '.join(known)}")
    return public(load_protocol(name, protocol_dir), name)


def list_all(protocol_dir: Path | None) -> list[ProtocolPublic]:
    from services.protocols import list_protocols, load_protocol

    return [public(load_protocol(name, protocol_dir), name)
            for name in list_protocols(protocol_dir)]
