"""`rcm-console bench`: measure the controller, the twin, recording and the live loop.

Prints a table with the issue's targets beside each number (or, with `--json`, one
object). Timings on a shared machine are noisy: the ratios (reference / optimised step,
the loop's error against its period) travel better than the absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from typing import Any

from server.cli.common import fail

TARGETS = {
    "controller_step_us_median": ("<=", 25.0),
    "twin_step_us_median": ("<=", 15.0),
    "loop_period_error_us_p99": ("<=", 500.0),
    "loop_overrun_fraction": ("<=", 0.001),
    "headless_realtime_factor": (">=", 1000.0),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="measure the controller step, the twin, "
                                                "recording and the 1 kHz loop")
    bench.add_argument("--seconds", type=float, default=60.0,
                       help="how long the 1 kHz loop runs (default 60)")
    bench.add_argument("--viewers", type=int, default=2,
                       help="viewers during the loop run, each in a process of its own "
                            "reading the stream and the 3D scene as a browser tab does "
                            "(default 2)")
    bench.add_argument("--steps", type=int, default=3000,
                       help="controller and twin steps timed (default 3000)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(handler=_bench)


def machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, {platform.system()}")


def run_bench(seconds: float, viewers: int, steps: int,
              progress: bool = False) -> dict[str, Any]:
    """All measurements, as the flat dictionary `--json` prints."""
    import numpy as np

    from server import bench

    def note(text: str) -> None:
        if progress:
            sys.stderr.write(f"\rbench: {text:<60s}")
            sys.stderr.flush()

    note("controller step")
    step_bench = bench.StepBench.create()
    optimised = bench.time_calls_us(step_bench.optimised, steps)
    reference = bench.time_calls_us(step_bench.reference, max(steps // 10, 50))
    note("twin step")
    twin = bench.twin_step_us(steps)
    reference_twin = bench.reference_twin_step_us(max(steps // 10, 50))
    note("MCAP writing")
    mcap = bench.mcap_us_per_sample(2000)
    note("headless run")
    realtime = bench.headless_realtime_factor()
    results: dict[str, Any] = {
        "controller_step_us_median": float(np.median(optimised)),
        "controller_step_us_p99": float(np.percentile(optimised, 99)),
        "reference_step_us_median": float(np.median(reference)),
        "twin_step_us_median": float(np.median(twin)),
        "reference_twin_step_us_median": float(np.median(reference_twin)),
        "mcap_us_per_sample": mcap,
        "headless_realtime_factor": realtime,
    }
    results["reference_over_controller"] = (results["reference_step_us_median"]
                                            / results["controller_step_us_median"])
    results["reference_over_twin"] = (results["reference_twin_step_us_median"]
                                      / results["twin_step_us_median"])
    results.update(bench.live_loop(
        seconds, viewers, record=True,
        progress=lambda f: note(f"1 kHz loop {100 * f:3.0f} % of {seconds:g} s")))
    results["loop_seconds"] = seconds
    results["loop_viewers"] = viewers
    results["machine"] = machine()
    note("done")
    if progress:
        sys.stderr.write("\n")
    return results


def target_verdict(key: str, value: float) -> str:
    if key not in TARGETS:
        return ""
    op, bound = TARGETS[key]
    ok = value <= bound if op == "<=" else value >= bound
    shown = f"{bound:.1%}" if key == "loop_overrun_fraction" else f"{bound:g}"
    return f"target {op} {shown}: {'met' if ok else 'NOT met'}"


def format_table(results: dict[str, Any]) -> str:
    rows = [
        ("controller_step_us_median", "us"), ("controller_step_us_p99", "us"),
        ("reference_step_us_median", "us"), ("reference_over_controller", "x"),
        ("twin_step_us_median", "us"), ("reference_twin_step_us_median", "us"),
        ("reference_over_twin", "x"), ("mcap_us_per_sample", "us"),
        ("headless_realtime_factor", "x real time"),
        ("loop_period_error_us_p50", "us"), ("loop_period_error_us_p99", "us"),
        ("loop_overrun_fraction", ""),
    ]
    lines = [f"rcm-console bench on {results['machine']}",
             f"1 kHz loop: {results['loop_seconds']:g} s, recording on, scene publisher on, "
             f"{results['loop_viewers']} viewers (stream and scene); "
             f"{results['loop_ticks']} ticks, "
             f"{results['loop_recording_dropped']} recorded samples dropped", ""]
    for key, unit in rows:
        value = results[key]
        shown = f"{value:.2%}" if key == "loop_overrun_fraction" else f"{value:,.1f} {unit}"
        lines.append(f"  {key:28s} {shown:>20s}   {target_verdict(key, value)}")
    return "\n".join(lines)


def _bench(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        return fail(f"--seconds must be positive, got {args.seconds}")
    if args.viewers < 0:
        return fail(f"--viewers must be >= 0, got {args.viewers}")
    if args.steps < 100:
        return fail(f"--steps must be at least 100, got {args.steps}")
    results = run_bench(args.seconds, args.viewers, args.steps, progress=not args.json)
    if args.json:
        print(json.dumps(results))
    else:
        print(format_table(results))
    return 0
