"""`rcm-console` entry point.

Each command lives in its own module exposing `register(subparsers)`, which adds its
parser and sets `handler` (a function taking the parsed args and returning an exit
status). Plain `rcm-console` is `rcm-console serve`. The modules are imported at
start-up, so a handler imports what it runs: `import server.cli` takes 0.1 s, the web
app's imports 4.6 s (`/usr/bin/time python -c "import server.web.app"`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from server.cli.common import ArgumentParser

# Modules that register commands, in the order `--help` lists them.
COMMAND_MODULES = (
    "server.cli.serve",
    "server.cli.run",
    "server.cli.params",
    "server.cli.reproduce",
    "server.cli.sweep",
    "server.cli.robustness",
    "server.cli.sessions",
    "server.cli.bench",
    "server.cli.robot",
)


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="rcm-console",
        description="Online RCM adjusting console and digital twin (Xia et al.).")
    subparsers = parser.add_subparsers(dest="command", parser_class=ArgumentParser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not args_list or (args_list[0].startswith("-") and args_list[0] not in ("-h", "--help")):
        args_list = ["serve", *args_list]
    args = parser.parse_args(args_list)
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
