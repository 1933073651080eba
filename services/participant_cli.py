"""``lunaa participant delete CODE --db ...``: a participant's withdrawal from the records."""

from __future__ import annotations

import argparse
import getpass
from typing import Any

from services.cli import UsageError


def register(sub: Any) -> None:
    p = sub.add_parser("participant", help="participants' records (withdrawal)")
    group = p.add_subparsers(dest="participant_command", required=True, metavar="COMMAND")
    d = group.add_parser("delete", help="delete every record of a participant (withdrawal); "
                                        "an audit row keeps when and by whom, no data")
    d.add_argument("code", help="the participant's pseudonymous code")
    d.add_argument("--db", required=True, help="SQLite file (or SQLAlchemy URL) of the study")
    d.set_defaults(func=run_delete)


def run_delete(args: argparse.Namespace) -> int:
    from storage import repo, withdrawal
    from storage.db import open_existing, session_factory

    engine = open_existing(args.db)
    try:
        with session_factory(engine)() as db:
            p = repo.get_participant_by_code(db, code=args.code)
            if p is None:
                raise UsageError(f"no participant {args.code!r} in {args.db}")
            try:
                counts = withdrawal.delete_participant(db, participant_id=p.id,
                                                 actor=f"cli {getpass.getuser()}")
            except withdrawal.ParticipantBusy as err:
                raise UsageError(str(err)) from None
    finally:
        engine.dispose()
    assert counts is not None
    print(f"deleted participant {args.code}: {counts['sessions']} session(s), "
          f"{counts['events']} event(s), {counts['replay_results']} replay result(s), "
          f"{counts.get('answers', 0)} questionnaire answer(s), {counts.get('consents', 0)} "
          f"consent(s); {counts.get('visits', 0)} study visit(s) kept as withdrawn, their "
          "slots freed; "
          "files exported earlier (lunaa export --out) are not tracked: delete them by hand")
    return 0
