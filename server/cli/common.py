"""Shared pieces of the command-line interface."""

from __future__ import annotations

import argparse
import sys

from controller.bounds import Bounds

# The options more than one command takes, with their bounds.
PERIOD_S = Bounds("the loop's period", "s", 0.001, 1.0)
SERVER_PORT = Bounds("the TCP port to listen on, 0 for any free one", "", 0, 65535)


class ArgumentParser(argparse.ArgumentParser):
    """argparse that prints one line and exits 2 on a usage error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def fail(message: str) -> int:
    """Report bad input as one line on stderr; return exit status 2."""
    sys.stderr.write(f"rcm-console: error: {message}\n")
    return 2


def out_of_bounds(args: argparse.Namespace, **options: Bounds) -> str | None:
    """The first of `options` (by name; unset ones skipped) outside its bounds, as a
    message for `fail`; None when all are within."""
    for name, bounds in options.items():
        value = getattr(args, name)
        if value is None:
            continue
        try:
            bounds.check(f"--{name}", value)
        except ValueError as exc:
            return str(exc)
    return None
