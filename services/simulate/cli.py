"""``lunaa simulate``: simulated participants through the real study server and services."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from services.cli import UsageError, check_protocols


def register(sub: Any) -> None:
    from services.launch.cli import add_config_options

    p = sub.add_parser(
        "simulate", help="run simulated participants through the study server and services",
        description="Create participants and sessions over REST and advise on each session's "
                    "tablet WebSocket with a simulated participant (colour prior in Ex.1, "
                    "feedback learning in Ex.1B, uncertainty on unknown objects in Ex.2, "
                    "response times around the paper's medians, synthetic OpenFace AUs).")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--protocol", help="ex1a, ex1b, ex2 or a lab's sorting protocol: one "
                                         "session per participant")
    what.add_argument("--study", help="a study (lunaa study list): one whole visit per "
                                      "participant (consent, answers, runs, breaks), "
                                      "one at a time per station")
    p.add_argument("--dropout", type=float, default=0.0, metavar="P",
                   help="with --study: abandon each visit with probability P, before a step "
                        "drawn at random (default 0)")
    p.add_argument("--participants", type=int, required=True, metavar="N")
    p.add_argument("--db", metavar="PATH",
                   help="SQLite file (or URL) of the study server started here; required "
                        "unless --server is given")
    p.add_argument("--seed", type=int, default=0, help="participants' draws (default 0)")
    p.add_argument("--variant", help="learner variant (default: the protocol's)")
    p.add_argument("--speed", choices=["real", "fast", "instant"], default="real",
                   help="fast: wait 2%% of each drawn RT, instant: not at all (recorded RTs "
                        "stay as drawn; the participant's clock is then virtual, see "
                        "services/simulate/driver.py)")
    p.add_argument("--server", metavar="URL",
                   help="use a running study server (e.g. from lunaa up) instead of starting one")
    p.add_argument("--token", help="experimenter token of --server (default "
                                   "$LUNAA_EXPERIMENTER_TOKEN)")
    p.add_argument("--station", action="append", metavar="NAME", default=[],
                   help="with --server: run the sessions at this station (booth), one at a "
                        "time; repeat for several stations (sessions run at the free ones, at "
                        "most one per station). Needed when the lab has stations")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="with --server: Zenoh router for the face_aus frames (none: no faces, "
                        "unless --secure or --zenoh-config names one)")
    add_config_options(p, "with --server: trust its ca.pem for the server's HTTPS and wss, "
                          "and publish the faces with its simulate.json5 (the simulate "
                          "credential, face_aus only)",
                       "with --server: Zenoh JSON5 config of the face_aus session (TLS, "
                       "auth)")
    p.add_argument("--prefix", default="sim", help="participant codes <prefix>-01 ... (reused "
                                                   "across protocols)")
    p.add_argument("--concurrency", type=int, default=4, help="sessions at a time (default 4)")
    p.add_argument("--camera", action="store_true", help="robot_sim sends camera frames")
    p.add_argument("--log-dir", help="logs of the started stack (default: a temporary dir)")
    p.add_argument("--json", metavar="FILE", help="write the per-session summary as JSON")
    p.add_argument("--keep-running", action="store_true",
                   help="keep the started stack (dashboard) up afterwards until Ctrl-C")
    p.set_defaults(func=run_simulate)


def _check_stations(api: Any, stations: tuple[str, ...]) -> None:
    """Before any session: a lab with stations needs ``--station``, and each named one must be
    known to the server (it would refuse every start with 422 otherwise)."""
    try:
        known = [str(s["name"]) for s in api.call("GET", "/api/stations")]
    except RuntimeError as err:
        raise UsageError(f"--server: GET /api/stations: {str(err).splitlines()[0]}") from None
    if known and not stations:
        raise UsageError(f"this lab has stations ({', '.join(known)}): name the one(s) the "
                         "sessions run at with --station")
    unknown = [n for n in stations if n not in known]
    if unknown:
        raise UsageError(f"--station {unknown[0]}: no such station at the server (known: "
                         f"{', '.join(known) or 'none'})")


@contextlib.contextmanager
def _connected(args: argparse.Namespace,
               before: Callable[[tuple[str, ...]], None] | None = None
               ) -> Iterator[tuple[Any, Any, Any, tuple[str, ...]]]:
    """Check the connection arguments, then start the stack (or reach ``--server``):
    (the started stack or None, the REST client, the Zenoh session or None, the stations),
    closed again (the Zenoh session, then the stack) however the block ends.
    ``before(stations)``: the caller's last checks, before anything starts."""
    from services.common import bus
    from services.common.keys import InvalidKey, validate_name
    from services.common.settings import ZenohSettings
    from services.launch.cli import zenoh_config_file
    from services.secure import CA_CERT
    from services.simulate.local_stack import Api, OwnStack, StackError

    if args.server is None and not args.db:
        raise UsageError("--db PATH is required (or --server URL of a running study server)")
    if (args.secure or args.zenoh_config) and args.server is None:
        raise UsageError(f"{'--secure' if args.secure else '--zenoh-config'} needs --server: "
                         "the stack simulate starts itself is on loopback; for a secured lab "
                         "start `lunaa up --secure DIR` and give its https:// URL to --server")
    config = zenoh_config_file(args, "simulate")
    cafile = None if not args.secure else str(
        Path(args.secure).expanduser().resolve() / CA_CERT)
    if args.station and args.server is None:
        raise UsageError("--station needs --server: the stack started here has no stations")
    try:
        stations = tuple(dict.fromkeys(validate_name(n, "station") for n in args.station))
    except InvalidKey as err:
        raise UsageError(f"--station: {err}") from None
    if before is not None:
        before(stations)
    stack = None
    if args.server is None:
        db = args.db if "://" in args.db else str(Path(args.db).expanduser().resolve())
        print(f"[simulate] starting router, services and study server (db {db})",
              file=sys.stderr, flush=True)
        try:
            stack = OwnStack(db, camera=args.camera, log_dir=args.log_dir)
        except StackError as err:
            print(str(err), file=sys.stderr)
            raise UsageError(f"the stack did not start: {str(err).splitlines()[0]}") from None
        api, endpoint = stack.api, stack.endpoint
        print(f"[simulate] dashboard {stack.base_url}/  token {stack.token}  logs "
              f"{stack.log_dir}", file=sys.stderr, flush=True)
    else:
        from services.common.defaults import TOKEN_ENV

        token = args.token or os.environ.get(TOKEN_ENV, "")
        if not token:
            raise UsageError(f"--server needs --token or ${TOKEN_ENV}")
        api, endpoint = Api(args.server, token, cafile=cafile), args.connect
        why = api.unhealthy()
        if why:
            raise UsageError(f"--server {args.server}: {why}")
        _check_stations(api, stations)
    z = None
    try:
        if endpoint or config:
            z = bus.open_session(ZenohSettings(mode="client",
                                               connect=[endpoint] if endpoint else [],
                                               config_file=config))
        yield stack, api, z, stations
    finally:
        if z is not None:
            z.close()
        if stack is not None:
            stack.close()


def _keep_running(args: argparse.Namespace, stack: Any) -> None:
    """``--keep-running``: the started stack (dashboard) stays up until Ctrl-C."""
    if stack is None or not args.keep_running:
        return
    print(f"[simulate] done; dashboard {stack.base_url}/ stays up, Ctrl-C to stop",
          file=sys.stderr, flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        while all(c.alive() for c in stack.children):
            time.sleep(0.5)


def run_study(args: argparse.Namespace) -> int:
    """``--study``: whole visits; the report line gives completed visits per condition and
    whether the assignment audit explains every visit."""
    from services.simulate.study import StudyConfig, audit_report, simulate_study
    from services.studies import StudyError, load_study

    if args.protocol is not None or args.variant:
        raise UsageError("--study runs the study's own protocols and variants: no "
                         "--protocol / --variant")
    if not 0.0 <= args.dropout < 1.0:
        raise UsageError(f"--dropout {args.dropout}: must be in [0, 1)")
    try:
        study = load_study(args.study)
    except (StudyError, LookupError) as err:
        raise UsageError(f"--study {args.study}: {str(err).splitlines()[0]}") from None

    def say(line: str) -> None:
        print(f"[simulate] {line}", file=sys.stderr, flush=True)

    def progress(r: Any) -> None:
        say(f"{r.code} visit {r.visit_id} ({r.condition}): {r.status}, {len(r.sessions)} "
            f"session(s), {r.answers} answer(s), {r.seconds:.1f} s"
            + (f"; ERRORS: {'; '.join(r.errors)}" if r.errors else ""))

    with _connected(args) as (stack, api, z, stations):
        cfg = StudyConfig(study=study.name, participants=args.participants,
                          dropout=args.dropout, seed=args.seed, speed=args.speed,
                          prefix=args.prefix, stations=stations)
        try:
            results = simulate_study(api, cfg, z, progress, say)
        except RuntimeError as err:  # the server refused an enrolment
            raise UsageError(str(err).splitlines()[0]) from None
        report = audit_report(api, study, results)
        _keep_running(args, stack)
    if args.json:
        Path(args.json).write_text(json.dumps({"study": study.name, "seed": args.seed,
                                               "dropout": args.dropout, **report,
                                               "visits": [r.as_dict() for r in results]},
                                              indent=2, default=str))
    done = report["completed"]
    print(f"{len(results)} visits of {study.name}: completed per condition "
          + ", ".join(f"{k} {v}" for k, v in done.items())
          + f" (difference {report['difference']}); {report['abandoned']} abandoned; audit "
          + ("explains every visit" if not report["unexplained"] else
             f"does NOT explain visits {report['unexplained']}"), flush=True)
    broken = [r for r in results if r.errors]
    return 1 if broken or report["unexplained"] else 0


def run_simulate(args: argparse.Namespace) -> int:
    from services.protocols import load_protocol
    from services.simulate.driver import SimConfig, simulate

    if args.participants < 1:
        raise UsageError(f"--participants {args.participants}: must be at least 1")
    if args.study is not None:
        return run_study(args)
    if args.dropout:
        raise UsageError("--dropout needs --study")
    if args.concurrency < 1:
        raise UsageError(f"--concurrency {args.concurrency}: must be at least 1")
    check_protocols([args.protocol])
    try:
        load_protocol(args.protocol)
    except (LookupError, ValueError) as err:
        raise UsageError(f"--protocol {args.protocol}: {str(err).splitlines()[0]}") from None
    cfgs: list[SimConfig] = []

    def config(stations: tuple[str, ...]) -> None:
        cfgs.append(SimConfig(protocol=args.protocol, participants=args.participants,
                              seed=args.seed, variant=args.variant, speed=args.speed,
                              prefix=args.prefix, concurrency=args.concurrency,
                              stations=stations))

    def progress(r: Any) -> None:
        print(f"[simulate] {r.code} {r.session_id}: {r.advice} advice "
              f"({r.wrong_advice} wrong), {r.rejected} rejected, {r.episodes} episodes, "
              f"{r.face_frames} face frames, {r.seconds:.1f} s"
              + (f"; ERRORS: {'; '.join(r.errors)}" if r.errors else ""),
              file=sys.stderr, flush=True)

    with _connected(args, config) as (stack, api, z, _stations):
        try:
            results = simulate(api, cfgs[0], z, progress,
                               lambda line: print(f"[simulate] {line}", file=sys.stderr,
                                                  flush=True))
        except RuntimeError as err:  # the server refused a participant or session
            raise UsageError(str(err).splitlines()[0]) from None
        _keep_running(args, stack)
    out = [r.as_dict() for r in results]
    if args.json:
        Path(args.json).write_text(json.dumps({"protocol": args.protocol, "seed": args.seed,
                                               "speed": args.speed, "sessions": out}, indent=2))
    n = sum(r.advice for r in results)
    wrong = sum(r.wrong_advice for r in results)
    stuck = [r for r in results if any(e.startswith("stuck") for e in r.errors)]
    print(f"{len(results)} sessions of {args.protocol}: {n} advice, "
          f"{wrong / n if n else 0:.1%} not optimal" +
          (f"; {len(stuck)} stuck: {', '.join(r.session_id for r in stuck)}" if stuck else ""),
          flush=True)
    return 1 if stuck else 0
