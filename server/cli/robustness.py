"""`rcm-console robustness`: the eye-rotation recovery with one condition changed at a
time and over two maps, in both human-caused modes and at both step sizes; writes
robustness.json, robustness.md and the maps' heatmaps into --out."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from server.cli.batch import ProgressBar, add_out_and_jobs, out_and_jobs_problem
from server.cli.common import fail

DEFAULT_OUT = "out/robustness"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "robustness", help="the recovery after an eye rotation, away from the calibration",
        description="Run the phantom's master-slave scenario with each condition changed "
                    "alone (eye-rotation axis and angle, tissue stiffness, slip force, RCM "
                    "depth error, trocar offset, thetadot_max, l_r unit, master signal), "
                    "in the paper's human-caused mode and in rcm-shift, at 0.1 s and 10 ms "
                    "steps, and over two maps; report how often each recovers.")
    parser.add_argument("--seeds", default="0-2", help="seeds: 0-4 or 0,3,7 (default: 0-2)")
    parser.add_argument("--no-maps", action="store_true",
                        help="only the one-at-a-time cases, not the two maps")
    add_out_and_jobs(parser, DEFAULT_OUT)
    parser.set_defaults(handler=_robustness)


def _robustness(args: argparse.Namespace) -> int:
    from server.reproduce.robustness import render_markdown, run_robustness, write_robustness
    from server.reproduce.sweep import SweepError, parse_seeds

    problem = out_and_jobs_problem(args)
    if problem:
        return fail(problem)
    out = Path(args.out)
    try:
        seeds = parse_seeds(args.seeds)
    except SweepError as exc:
        return fail(str(exc))
    started = time.perf_counter()
    results = run_robustness(seeds, args.jobs, not args.no_maps,
                             ProgressBar(sys.stderr, label="robustness"))
    results["elapsed_s"] = time.perf_counter() - started
    try:
        written = write_robustness(out, results)
    except OSError as exc:
        return fail(f"cannot write into --out {out}: {exc}")
    print(render_markdown(results))
    print(f"{results['elapsed_s']:.0f} s; wrote " + ", ".join(str(p) for p in written))
    return 0
