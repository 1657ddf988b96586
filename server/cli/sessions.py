"""`rcm-console sessions list|inspect|recover` and `rcm-console resim`.

FILE arguments take a path to an .mcap file or a session id in the sessions directory
(`--dir`, else $RCM_SESSIONS_DIR, else ~/.local/share/rcm-console/sessions). Problems
with a file or an argument print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from controller.params import STRATEGIES
from server.cli.common import ArgumentParser, fail


def register(subparsers: argparse._SubParsersAction) -> None:
    sessions = subparsers.add_parser("sessions", help="list, inspect or recover recordings")
    sub = sessions.add_subparsers(dest="sessions_command", required=True,
                                  metavar="{list,inspect,recover}", parser_class=ArgumentParser)

    listing = sub.add_parser("list", help="list the recordings in the sessions directory")
    _add_dir(listing)
    listing.add_argument("--json", action="store_true", help="print one JSON object")
    listing.set_defaults(handler=_list)

    inspect = sub.add_parser("inspect", help="channels, metadata and metrics of a recording")
    inspect.add_argument("file", metavar="FILE", help="an .mcap file or a session id")
    _add_dir(inspect)
    inspect.add_argument("--json", action="store_true", help="print one JSON object")
    inspect.set_defaults(handler=_inspect)

    recover = sub.add_parser("recover", help="rebuild a recording cut short (e.g. killed)")
    recover.add_argument("file", metavar="FILE", help="an .mcap file or a session id")
    _add_dir(recover)
    where = recover.add_mutually_exclusive_group()
    where.add_argument("-o", "--output", metavar="OUT.mcap", default=None,
                       help="where to write (default: FILE-recovered.mcap beside it)")
    where.add_argument("--in-place", action="store_true",
                       help="replace FILE, keeping the damaged file as FILE.damaged")
    recover.add_argument("--json", action="store_true", help="print one JSON object")
    recover.set_defaults(handler=_recover)

    resim = subparsers.add_parser(
        "resim", help="re-run a recording's operator inputs with other parameters")
    resim.add_argument("file", metavar="FILE", help="an .mcap file or a session id")
    _add_dir(resim)
    resim.add_argument("--strategy", choices=STRATEGIES, default=None,
                       help="strategy for the whole re-run")
    resim.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE",
                       help="override a parameter or scenario value, e.g. beta_mN=50")
    resim.add_argument("--record", metavar="OUT.mcap", default=None,
                       help="record the re-run as a session of its own")
    resim.add_argument("--json", action="store_true", help="print one JSON object")
    resim.set_defaults(handler=_resim)


def _add_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dir", dest="sessions_dir", default=None, metavar="DIR",
                        help="sessions directory (default: $RCM_SESSIONS_DIR or "
                             "~/.local/share/rcm-console/sessions)")


def _sessions_dir(args: argparse.Namespace) -> Path:
    from sessions.catalogue import default_sessions_dir

    return Path(args.sessions_dir) if args.sessions_dir else default_sessions_dir()


def _resolve(args: argparse.Namespace) -> Path:
    """FILE as a path, else as a session id; raises SessionError."""
    from sessions.catalogue import (
        InvalidSessionIdError,
        SessionNotFoundError,
        session_path,
    )
    from sessions.reader import SessionError

    path = Path(args.file)
    if path.is_file():
        return path
    try:
        return session_path(_sessions_dir(args), args.file)
    except (InvalidSessionIdError, SessionNotFoundError) as exc:
        raise SessionError(f"{args.file}: no such file (nor session id: {exc})") from exc


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def _list(args: argparse.Namespace) -> int:
    from sessions.catalogue import Catalogue

    directory = _sessions_dir(args)
    entries = Catalogue(directory).list()
    if args.json:
        print(json.dumps({"dir": str(directory), "sessions": entries}))
        return 0
    if not entries:
        print(f"no sessions in {directory}")
        return 0
    print(f"{'id':32s} {'created':25s} {'duration':>9s} {'strategy':10s} "
          f"{'peak |tau|':>11s}  status")
    for e in entries:
        status = e["status"] if e["status"] == "ok" else f"{e['status']}: {e['error']}"
        print(f"{e['id']:32s} {e['created']:25s} {_fmt(e['duration_s'], '8.1f', 's'):>9s} "
              f"{e['strategy'] or '-':10s} {_fmt(e['peak_force_mN'], '8.0f', ' mN'):>11s}  "
              f"{status}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from server.cli.run import format_summary
    from sessions.catalogue import inspect_session
    from sessions.reader import SessionError

    try:
        result = inspect_session(_resolve(args))
    except SessionError as exc:
        return fail(str(exc))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"session {result['id']}  ({result['file']})")
    print(f"  scenario {result['scenario']}  strategy {result['strategy']}  seed "
          f"{result['seed']}  source {result['source']}")
    print(f"  recorded {result['created']} with rcm-console {result['software_version']}")
    dropped = result["dropped"]
    print(f"  duration {result['duration_s']:.1f} s, {result['samples']} samples"
          + (f" ({dropped} dropped by the recorder)" if dropped else ""))
    print("  channels")
    for row in result["channels"]:
        print(f"    {row['topic']:14s} {row['schema']:26s} {row['messages']:8d}")
    if result["events"]:
        print("  events   " + ", ".join(f"{k} {n}" for k, n in result["events"].items()))
    if result["metrics"]:
        print("\n".join("  " + line for line in format_summary(result["metrics"]).splitlines()))
    return 0


def _recover(args: argparse.Namespace) -> int:
    from sessions.reader import SessionError
    from sessions.recover import recover_session

    try:
        report = recover_session(_resolve(args), args.output, in_place=args.in_place)
    except SessionError as exc:
        return fail(str(exc))
    if args.json:
        print(json.dumps(report.as_dict()))
        return 0
    if report.intact:
        print(f"{report.source}: intact (it has its footer and index); nothing to recover")
        return 0
    print(f"recovered {report.source} -> {report.output}")
    last = report.last_sample_time_s
    print(f"  {report.samples} samples salvaged"
          + ("" if last is None else f", the last at {last:.2f} s"))
    print("  " + ", ".join(f"{topic} {n}" for topic, n in sorted(report.messages.items())))
    print(f"  {report.discarded_bytes} bytes after the last complete record discarded"
          + (f" (reading stopped: {report.stopped_by})" if report.stopped_by else ""))
    return 0


def _resim(args: argparse.Namespace) -> int:
    from server.cli.run import format_summary
    from sessions.reader import SessionError, load_session
    from sessions.recording import RecordingError
    from sessions.resim import ResimError, metrics, record_rerun, resimulate

    try:
        session = load_session(_resolve(args))
        result = resimulate(session, args.strategy, args.overrides)
        out = metrics(result)
        if args.record:
            record_rerun(result, args.record, session)
            out["recording"] = args.record
    except (SessionError, ResimError, RecordingError) as exc:
        return fail(str(exc))
    if args.json:
        print(json.dumps(out))
        return 0
    changes = ", ".join(f"{k}={v}" for k, v in out["changes"].items()) or "no changes"
    print("original")
    print(format_summary(out["original"]) if out["original"] else "  (no samples)")
    print(f"\nre-run ({changes})")
    print(format_summary(out["rerun"]) if out["rerun"] else "  (no samples)")
    print()
    if not out["changes"]:
        if out["identical"]:
            print("the re-run reproduces every recorded sample exactly")
        else:
            diff = out["first_difference"]
            print(f"the re-run differs from the recording (first at sample {diff['sample']}, "
                  f"{diff['key']})")
    for note in out["notes"]:
        print(f"note: {note}")
    if args.record:
        print(f"re-run recorded to {args.record}")
    return 0
