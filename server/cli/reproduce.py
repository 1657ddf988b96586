"""`rcm-console reproduce`: the paper's Fig. 4-7 and Table I on the twin, in one command.

Writes results.json, table1.csv, fig4.png .. fig7.png and report.md into --out; with
--json the results object also goes to stdout. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TextIO

from server.cli.common import fail

DEFAULT_REPEATS = 10  # as in the paper
DEFAULT_OUT = "out/reproduce"


def default_jobs() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reproduce", help="run the paper's experiments on the twin; write figures and a report",
        description="Run Fig. 4-5 (phantom master-slave), Fig. 6 (l_r x beta sweep) and "
                    "Fig. 7 / Table I (porcine sweep) on the digital twin, in parallel, and "
                    "write results.json, table1.csv, fig4-7.png and report.md.")
    parser.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                        help=f"output directory, created if missing (default: {DEFAULT_OUT})")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, metavar="N",
                        help=f"repeats per configuration, seeds 0..N-1 (default: "
                             f"{DEFAULT_REPEATS}, as in the paper)")
    parser.add_argument("--jobs", type=int, default=default_jobs(), metavar="N",
                        help="worker processes (default: the number of cores)")
    parser.add_argument("--json", action="store_true",
                        help="also print the results object as JSON on stdout")
    parser.add_argument("--neighbourhood", type=int, default=0, metavar="N",
                        help="also check every claim with each calibrated constant at "
                             "x0.8 and x1.25, one at a time, at 0.1 s and 10 ms steps, in "
                             "both human-caused modes, N repeats a point (52 points; N = 1 "
                             "takes about 10 min on 2 cores); default 0: not")
    parser.set_defaults(handler=_reproduce)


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


def _check_out_dir(out: Path) -> str | None:
    """The problem with --out, or None when it is (or can become) a directory."""
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a directory"
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"--out {out}: {parent} is not a directory"
            break
    return None


def _reproduce(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        return fail(f"--repeats must be a positive integer, got {args.repeats}")
    if args.jobs < 1:
        return fail(f"--jobs must be a positive integer, got {args.jobs}")
    if args.neighbourhood < 0:
        return fail(f"--neighbourhood must be 0 or a positive integer, got "
                    f"{args.neighbourhood}")
    out = Path(args.out)
    problem = _check_out_dir(out)
    if problem:
        return fail(problem)

    # Imported here so that `--help` and argument errors stay fast.
    from controller.scenario import ScenarioError
    from server.reproduce.experiments import reproduce
    from server.reproduce.figures import write_figures
    from server.reproduce.neighbourhood import run_neighbourhood
    from server.reproduce.report import write_report, write_table1_csv

    try:
        results = reproduce(args.repeats, args.jobs, ProgressBar(sys.stderr))
        if args.neighbourhood:
            results["neighbourhood"] = run_neighbourhood(
                args.neighbourhood, args.jobs, ProgressBar(sys.stderr, label="neighbourhood"))
    except ScenarioError as exc:
        # A built-in scenario that does not load is the installation's fault, not the
        # user's input: exit status 1, not 2.
        sys.stderr.write(f"rcm-console: error: a built-in scenario does not load: {exc}\n")
        return 1
    # Strict JSON: a NaN in the results is a bug to see, not a file other tools reject.
    text = json.dumps(results, indent=1, allow_nan=False)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(text + "\n")
        written = [out / "results.json", write_table1_csv(results, out / "table1.csv"),
                   *write_figures(results, out), write_report(results, out)]
    except OSError as exc:
        return fail(f"cannot write into --out {out}: {exc}")
    if args.json:
        print(text)
    else:
        print(format_summary(results, written))
    return 0


def format_summary(results: dict, written: list[Path]) -> str:
    """A few lines for the terminal: Table I, the claims and the files written."""
    lines = ["Table I (porcine eye): force reduction / angle range vs the fixed RCM"]
    for row in results["table1"]:
        lines.append(f"  {row['strategy']:13s} {row['force_reduction_pct']:6.1f} % / "
                     f"{row['angle_range_pct']:6.1f} %   ({row['steps']:.0f} steps)")
    claims = results["claims"]
    holding = sum(c["holds"] for c in claims)
    lines.append(f"{holding} of {len(claims)} of the paper's claims hold on the twin"
                 + ("" if holding == len(claims) else "; not holding:"))
    lines += [f"  - {c['claim']}: {c['twin']}" for c in claims if not c["holds"]]
    lines.append(f"wrote {', '.join(p.name for p in written)} into {written[0].parent}")
    return "\n".join(lines)
