"""What the batch commands (reproduce, sweep, robustness) share: their --out and --jobs
options and checks, and the progress bar on stderr."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import TextIO


def default_jobs() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def add_out_and_jobs(parser: argparse.ArgumentParser, default_out: str,
                     jobs_help: str = "worker processes (default: the number of cores)"
                     ) -> None:
    """--out DIR and --jobs N."""
    parser.add_argument("--out", default=default_out, metavar="DIR",
                        help=f"output directory, created if missing (default: {default_out})")
    parser.add_argument("--jobs", type=int, default=default_jobs(), metavar="N",
                        help=jobs_help)


def out_and_jobs_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with --jobs or --out, or None."""
    if args.jobs < 1:
        return f"--jobs must be a positive integer, got {args.jobs}"
    return out_dir_problem(Path(args.out))


def out_dir_problem(out: Path) -> str | None:
    """The problem with --out, or None when it is (or can become) a directory."""
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a directory"
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"--out {out}: {parent} is not a directory"
            break
    return None


class ProgressBar:
    """A plain-text progress bar on a stream: redrawn in place on a terminal, one line
    per tenth of the work otherwise (logs stay short)."""

    def __init__(self, stream: TextIO, width: int = 30, label: str = "reproduce") -> None:
        self.stream = stream
        self.label = label
        self.width = width
        self.start = time.monotonic()
        self.interactive = stream.isatty()
        self.last_tenth = -1

    def __call__(self, done: int, total: int) -> None:
        elapsed = time.monotonic() - self.start
        filled = self.width * done // total
        text = (f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] "
                f"{done}/{total} runs, {elapsed:.0f} s")
        if self.interactive:
            self.stream.write("\r" + text + ("\n" if done == total else ""))
        elif (tenth := 10 * done // total) > self.last_tenth:
            self.last_tenth = tenth
            self.stream.write(text + "\n")
        self.stream.flush()
