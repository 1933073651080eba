"""The study server's view of the protocol files (services.protocols): names, tablet rules and
the words the pages show for the task's actions and states."""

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


def labels(protocol: Protocol) -> dict[str, dict[str, str]]:
    """What the pages show for the task's names: ``{"actions": {name: label}, "states":
    {name: label}}``, sent in the tablet's ``hello`` (actions) and the dashboard's session
    frame, so no page parses a name. Sorting: the env's own words, boxes by the protocol's
    labels (:meth:`~services.robot_sim.sorting.SortingEnv.action_label`, ``state_label``);
    a gridworld: its moves in words ("Up"), its cells by their names (no entry)."""
    if protocol.task == "gridworld":
        from services.robot_sim.gridworld import Action

        return {"actions": {a.name: a.name.capitalize() for a in Action}, "states": {}}
    from services.robot_sim.factory import protocol_sorting_env

    env = protocol_sorting_env(protocol)
    return {"actions": {n: env.action_label(a) for a, n in enumerate(env.action_names)},
            "states": {n: env.state_label(s) for s, n in enumerate(env.state_names)}}
