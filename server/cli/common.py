"""Shared pieces of the command-line interface."""

from __future__ import annotations

import argparse
import sys


class ArgumentParser(argparse.ArgumentParser):
    """argparse that prints one line and exits 2 on a usage error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def fail(message: str) -> int:
    """Report bad input as one line on stderr; return exit status 2."""
    sys.stderr.write(f"rcm-console: error: {message}\n")
    return 2
