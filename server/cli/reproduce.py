"""`rcm-console reproduce`: the paper's Fig. 4-8 and Table I on the twin, in one command.

Writes results.json, table1.csv, the figures and report.md into --out; with --json the
results object also goes to stdout. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from server.cli.batch import ProgressBar, add_out_and_jobs, out_and_jobs_problem
from server.cli.common import fail

DEFAULT_REPEATS = 10  # as in the paper
DEFAULT_OUT = "out/reproduce"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reproduce", help="run the paper's experiments on the twin; write figures and a report",
        description="Run Fig. 4-5 (phantom master-slave), Fig. 6 (l_r x beta sweep) and "
                    "Fig. 7 / Table I (porcine sweep) on the digital twin, in parallel, and "
                    "write results.json, table1.csv, the figures and report.md.")
    add_out_and_jobs(parser, DEFAULT_OUT)
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, metavar="N",
                        help=f"repeats per configuration, seeds 0..N-1 (default: "
                             f"{DEFAULT_REPEATS}, as in the paper)")
    parser.add_argument("--json", action="store_true",
                        help="also print the results object as JSON on stdout")
    parser.add_argument("--neighbourhood", type=int, default=0, metavar="N",
                        help="also check every claim with each calibrated constant at "
                             "x0.8 and x1.25, one at a time, at 0.1 s and 10 ms steps, in "
                             "both human-caused modes, N repeats a point (52 points; N = 1 "
                             "took 9 min on 2 cores; the trend claims need N >= 3); "
                             "default 0: not")
    parser.set_defaults(handler=_reproduce)


def _reproduce(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        return fail(f"--repeats must be a positive integer, got {args.repeats}")
    if args.neighbourhood < 0:
        return fail(f"--neighbourhood must be 0 or a positive integer, got "
                    f"{args.neighbourhood}")
    problem = out_and_jobs_problem(args)
    if problem:
        return fail(problem)
    out = Path(args.out)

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
