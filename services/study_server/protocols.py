"""The study server's view of the protocol files (services.protocols): names and tablet rules."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.study_server.schemas import ProtocolPublic


def _dump(protocol: Any) -> dict[str, Any]:
    dump = getattr(protocol, "model_dump", None)
    return dict(dump(mode="json")) if callable(dump) else {}


def public(protocol: Any, name: str | None = None) -> ProtocolPublic:
    """Name, instructions, feedback and rejection rules of one loaded protocol."""
    instructions = getattr(protocol, "instructions", "") or ""
    if isinstance(instructions, (list, tuple)):
        instructions = "\n".join(str(i) for i in instructions)
    return ProtocolPublic(
        name=str(name or getattr(protocol, "name", "")),
        title=str(getattr(protocol, "title", "") or ""),
        description=str(getattr(protocol, "description", "") or ""),
        instructions=str(instructions),
        feedback=bool(getattr(protocol, "feedback_after_episode", False)),
        may_reject=bool(getattr(protocol, "may_reject_advice", False)),
        default_variant=getattr(protocol, "default_variant", None),
        detail=_dump(protocol),
    )


def load(name: str, protocol_dir: Path | None) -> ProtocolPublic:
    """One protocol by name (never a path); LookupError if unknown, ValueError if invalid."""
    from services.protocols import list_protocols, load_protocol

    known = list_protocols(protocol_dir)
    if name not in known:
        raise LookupError(f"unknown protocol {name!r}; known: {', '.join(known)}")
    return public(load_protocol(name, protocol_dir), name)


def list_all(protocol_dir: Path | None) -> list[ProtocolPublic]:
    from services.protocols import list_protocols, load_protocol

    out = []
    for item in list_protocols(protocol_dir):
        if isinstance(item, str):
            out.append(public(load_protocol(item, protocol_dir), item))
        else:
            out.append(public(item))
    return out
