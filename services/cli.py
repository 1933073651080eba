"""The ``lunaa`` command: one argparse tree, each subcommand group registered by its own module.

A group module exposes ``register(subparsers) -> None``; it adds its parser(s) and sets
``func`` (called with the parsed args, returns an exit code). Bad arguments and
:class:`UsageError` end in a one-line error, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Iterable, Sequence
from typing import NoReturn

#: Modules that register subcommand groups; add one line per group.
GROUPS: tuple[str, ...] = (
    "services.reproduction.cli",
    "services.replay.cli",
    "services.launch.cli",
    "services.play.cli",
    "services.export.cli",
    "services.study_server.cli",
    "services.simulate.cli",
    "services.analysis.cli",
    "services.secure",
    "services.participant_cli",
    "services.studies.cli",
)


def add_study_option(parser: argparse.ArgumentParser) -> None:
    """``--study NAME``: only the sessions of the study's visits (replay, analyze cues)."""
    parser.add_argument("--study", default=None, metavar="NAME",
                        help="only the sessions of this study's visits (lunaa study list)")


def study_sessions(db: str, study: str) -> tuple[str, ...]:
    """The session ids of ``study``'s visits in database ``db``; a study the database does
    not hold, or one without sessions yet, is a UsageError naming it."""
    from sqlalchemy import select

    from storage.db import open_existing, session_factory
    from storage.models import Study
    from storage.visits import study_session_ids

    engine = open_existing(db)
    try:
        with session_factory(engine)() as s:
            if s.scalar(select(Study.id).where(Study.name == study)) is None:
                known = sorted(s.scalars(select(Study.name)))
                raise UsageError(f"--study {study}: not in {db} (it holds "
                                 f"{', '.join(known) or 'no study'})")
            ids = tuple(study_session_ids(s, study=study))
    finally:
        engine.dispose()
    if not ids:
        raise UsageError(f"--study {study}: no session of its visits in {db} yet")
    return ids


class UsageError(Exception):
    """A problem with the user's input, reported as one line on stderr with exit code 2."""


class Parser(argparse.ArgumentParser):
    """Bad arguments end in one line on stderr (exit 2), not argparse's usage block.

    ``add_subparsers`` makes its sub-parsers of the parent's class, so every group and
    subcommand under :func:`build_parser` answers the same way.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def check_protocols(names: Iterable[str], directory: str | None = None) -> None:
    """The one check of every ``--protocol``: UsageError ``unknown protocol 'exa1'; known: ex1a,
    ex1b, ex2`` for a name that is neither a built-in protocol nor one of the lab's
    (``directory``, ``$LUNAA_PROTOCOL_DIR``). A file path is left to the protocol loader."""
    from services.protocols import list_protocols
    from services.protocols.models import SUFFIXES

    known = list_protocols(directory)
    for name in names:
        if "/" in name or os.sep in name or name.endswith(SUFFIXES):
            continue
        if name not in known:
            raise UsageError(f"unknown protocol {name!r}; known: {', '.join(known)}")


def add_participants_option(parser: argparse.ArgumentParser) -> None:
    """``--participants real|simulated|all`` of the jobs over recorded sessions (default all)."""
    parser.add_argument("--participants", choices=("real", "simulated", "all"), default="all",
                        help="whose sessions: real people, lunaa simulate's simulated "
                             "participants, or all (default; a mix is warned about)")


def print_participants(counts: dict[str, int]) -> None:
    """The first report line (participants used, by kind) and the mixing warning."""
    from services.analysis.load import participants_report

    line, warning = participants_report(counts)
    print(line)
    if warning:
        print(warning, file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lunaa", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in GROUPS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UsageError, ValueError, OSError) as exc:
        print(f"lunaa: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lunaa: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Under `python -m services.cli` this module is __main__, a second copy whose UsageError
    # differs from the one the subcommand modules import: run the package module's main.
    from services.cli import main as _main

    sys.exit(_main())
