"""Study protocols as data files (ex1a, ex1b, ex2 built in; a lab adds its own by adding a file)."""

from services.protocols.models import (
    AdvicePhase,
    Box,
    GridworldTask,
    PlannedEpisode,
    Protocol,
    ProtocolError,
    Run,
    SortObject,
    UnknownProtocol,
    list_protocols,
    load_protocol,
    load_protocol_cached,
    load_protocol_file,
    load_protocol_named,
    parse_protocol,
    planned_episodes,
    protocol_dirs,
    warm_protocols,
)

__all__ = [
    "AdvicePhase", "Box", "GridworldTask", "PlannedEpisode", "Protocol", "ProtocolError", "Run",
    "SortObject", "UnknownProtocol", "list_protocols", "load_protocol", "load_protocol_cached",
    "load_protocol_file", "load_protocol_named", "parse_protocol", "planned_episodes",
    "protocol_dirs", "warm_protocols",
]
