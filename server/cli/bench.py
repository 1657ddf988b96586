"""`rcm-console bench`: measure the controller, the twin, recording, a sweep's
throughput, the live loop with 0-10 viewers, (`--robot-link`) the robot link and
(`--page`) the console's page in headless Chromium.

Prints a table with the issue's targets beside each number (or, with `--json`, one
object). Timings on a shared machine are noisy: the ratios (reference / optimised step,
numpy's path / the compiled one, the loop's error against its period) travel better
than the absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from typing import Any

from server.cli.batch import default_jobs
from server.cli.common import fail

TARGETS = {
    "controller_step_us_median": ("<=", 25.0),
    "twin_step_us_median": ("<=", 15.0),
    "loop_period_error_us_p99": ("<=", 500.0),
    "loop_overrun_fraction": ("<=", 0.001),
    # Issue 15 (the step's targets, 1000x before it), on a quiet 2-core machine: the
    # headless factor; 5 viewers with recording; the UDP link.
    "headless_realtime_factor": (">=", 2000.0),
    "loop_period_error_us_p99_5_viewers": ("<=", 500.0),
    "loop_overrun_fraction_5_viewers": ("<=", 0.001),
    "robot_link_latency_us_p99_udp": ("<=", 1000.0),
    "robot_link_missed_fraction_udp": ("<=", 0.0),
    # Issue 14: a panel change shows on the page within 100 ms p95, in the 3D view mode
    # a software-rendered browser starts in (light), with the loop at its rate.
    "page_change_ms_p95_light": ("<=", 100.0),
}
PAGE_CHANGES = 40
MAX_VIEWERS = 10
LINK_TRANSPORTS = ("udp", "tcp")


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="measure the controller step, the twin, "
                                                "recording and the 1 kHz loop")
    bench.add_argument("--seconds", type=float, default=60.0,
                       help="how long the 1 kHz loop runs (default 60)")
    bench.add_argument("--viewers", type=viewer_counts, default=(2,), metavar="N[,N...]",
                       help="viewers during the loop run, each in a process of its own "
                            "reading the stream and the 3D scene as a browser tab does "
                            f"(0-{MAX_VIEWERS}, default 2); a list such as 2,5,10 runs "
                            "the loop once for each count")
    bench.add_argument("--robot-link", action="store_true",
                       help="also run the console's loop on the fake robot in a process "
                            "of its own, at 1 kHz for --seconds over UDP, then over TCP, "
                            "and report the robot's STATE-to-command latency")
    bench.add_argument("--page", action="store_true",
                       help="also open the console (the twin, 10 ms) in Debian's headless "
                            f"Chromium and, in each 3D view mode, time {PAGE_CHANGES} panel "
                            "changes from key press to page; needs the test extra")
    bench.add_argument("--steps", type=int, default=3000,
                       help="controller and twin steps timed (default 3000)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(handler=_bench)


def machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, {platform.system()}")


def viewer_counts(text: str) -> tuple[int, ...]:
    """--viewers: 'N' or 'N,M,...', each in 0..MAX_VIEWERS, none twice."""
    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a count or a list of counts like 2,5,10") from None
    if any(not 0 <= n <= MAX_VIEWERS for n in counts) or len(set(counts)) < len(counts):
        raise argparse.ArgumentTypeError(
            f"{text!r}: each count must be in 0..{MAX_VIEWERS}, none twice")
    return counts


def viewer_keys(count: int, loop: dict[str, Any]) -> dict[str, Any]:
    """One viewer count's keys: the loop's figures and the viewers' message rates (the
    mean and the slowest viewer's; None without viewers)."""
    stream, scene = loop["loop_viewer_messages_per_s"], loop["loop_viewer_scene_frames_per_s"]
    suffix = f"_{count}_viewers"
    return {
        f"loop_period_error_us_p50{suffix}": loop["loop_period_error_us_p50"],
        f"loop_period_error_us_p99{suffix}": loop["loop_period_error_us_p99"],
        f"loop_overrun_fraction{suffix}": loop["loop_overrun_fraction"],
        f"loop_recording_dropped{suffix}": loop["loop_recording_dropped"],
        f"viewer_stream_hz{suffix}": sum(stream) / len(stream) if stream else None,
        f"viewer_stream_hz_min{suffix}": min(stream, default=None),
        f"viewer_scene_hz{suffix}": sum(scene) / len(scene) if scene else None,
        f"viewer_scene_hz_min{suffix}": min(scene, default=None),
    }


def link_keys(transport: str, latency: Any) -> dict[str, Any]:
    """One transport's keys from the robot's `LinkLatency`."""
    states = max(latency.states, 1)
    values = {
        "robot_link_latency_us_p50": latency.latency_us_p50,
        "robot_link_latency_us_p99": latency.latency_us_p99,
        "robot_link_latency_us_p999": latency.latency_us_p999,
        "robot_link_latency_us_max": latency.latency_us_max,
        "robot_link_missed_fraction": latency.missed_fraction,
        "robot_link_late_fraction": latency.late / states,
        "robot_link_unanswered_fraction": latency.unanswered / states,
        "robot_link_sequence_gaps": latency.sequence_gaps,
        "robot_link_states": latency.states,
    }
    return {f"{name}_{transport}": value for name, value in values.items()}


def run_bench(seconds: float, viewers: tuple[int, ...], steps: int,
              progress: bool = False, robot_link: bool = False,
              page: bool = False) -> dict[str, Any]:
    """All measurements, as the flat dictionary `--json` prints. The loop's unsuffixed
    keys are from the first viewer count's run."""
    import numpy as np

    from controller import kernels
    from server import bench
    from server.benchmarks.page import page_responsiveness
    from server.benchmarks.robot_link import robot_link as measure_link
    from server.benchmarks.throughput import sweep_throughput

    def note(text: str) -> None:
        if progress:
            sys.stderr.write(f"\rbench: {text:<60s}")
            sys.stderr.flush()

    note("controller step")
    active = kernels.prepare()  # numba's import and compilation, before any timing
    by_kernels = bench.controller_step_us(
        steps, ("numba", "numpy") if active == "numba" else ("numpy",))
    optimised, on_numpy = by_kernels[active], by_kernels["numpy"]
    reference = bench.time_calls_us(bench.StepBench.create().reference, max(steps // 10, 50))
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
        "controller_step_kernels": active,
        "controller_step_numpy_us_median": float(np.median(on_numpy)),
        "reference_step_us_median": float(np.median(reference)),
        "twin_step_us_median": float(np.median(twin)),
        "reference_twin_step_us_median": float(np.median(reference_twin)),
        "mcap_us_per_sample": mcap,
        "headless_realtime_factor": realtime,
    }
    results["reference_over_controller"] = (results["reference_step_us_median"]
                                            / results["controller_step_us_median"])
    results["numpy_over_controller"] = (results["controller_step_numpy_us_median"]
                                        / results["controller_step_us_median"])
    results["reference_over_twin"] = (results["reference_twin_step_us_median"]
                                      / results["twin_step_us_median"])
    note("sweep throughput")
    results.update(sweep_throughput(default_jobs()))
    for index, count in enumerate(viewers):
        loop = bench.live_loop(
            seconds, count, record=True,
            progress=lambda f, n=count: note(f"1 kHz loop, {n} viewers, {100 * f:3.0f} % "
                                             f"of {seconds:g} s"))
        if index == 0:
            results.update(loop)
        results.update(viewer_keys(count, loop))
    results["loop_seconds"] = seconds
    results["loop_viewers"] = viewers[0]
    results["loop_viewer_counts"] = list(viewers)
    if robot_link:
        for transport in LINK_TRANSPORTS:
            results.update(link_keys(transport, measure_link(
                transport, seconds,
                progress=lambda f, t=transport: note(f"robot link over {t}, {100 * f:3.0f} "
                                                     f"% of {seconds:g} s"))))
        results["robot_link_seconds"] = seconds
    if page:
        modes = page_responsiveness(PAGE_CHANGES, progress=note)
        for mode in modes:
            results.update(mode.keys())
        results["page_changes"] = PAGE_CHANGES
        results["page_modes"] = [mode.mode for mode in modes]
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
    shown = f"{bound:.1%}" if "fraction" in key else f"{bound:g}"
    return f"target {op} {shown}: {'met' if ok else 'NOT met'}"


def _row(key: str, value: Any, unit: str) -> str:
    if value is None:
        shown = "-"
    elif "fraction" in key:
        shown = f"{value:.2%}"
    else:
        shown = f"{value:,.1f} {unit}".rstrip()
    verdict = target_verdict(key, value) if value is not None else ""
    return f"  {key:36s} {shown:>16s}   {verdict}".rstrip()


def format_table(results: dict[str, Any]) -> str:
    rows = [
        ("controller_step_us_median", "us"), ("controller_step_us_p99", "us"),
        ("controller_step_numpy_us_median", "us"), ("numpy_over_controller", "x"),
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
             f"{results['loop_recording_dropped']} recorded samples dropped",
             f"controller step: the learning step on {results['controller_step_kernels']} "
             "(controller.kernels)", ""]
    lines += [_row(key, results[key], unit) for key, unit in rows]
    lines += ["", f"sweep throughput: {results['sweep_runs']} runs of a fixed phantom-sweep "
                  f"grid on {results['sweep_jobs']} processes in {results['sweep_seconds']:.1f} s",
              _row("sweep_runs_per_s", results["sweep_runs_per_s"], "runs/s")]
    for count in results["loop_viewer_counts"]:
        suffix = f"_{count}_viewers"
        lines += ["", f"1 kHz loop with {count} viewers (recording on): "
                      f"{results['loop_recording_dropped' + suffix]} recorded samples dropped"]
        lines += [_row(name + suffix, results[name + suffix], unit) for name, unit in (
            ("loop_period_error_us_p50", "us"), ("loop_period_error_us_p99", "us"),
            ("loop_overrun_fraction", ""), ("viewer_stream_hz", "Hz"),
            ("viewer_stream_hz_min", "Hz"), ("viewer_scene_hz", "Hz"),
            ("viewer_scene_hz_min", "Hz"))]
    if "robot_link_seconds" in results:
        for transport in LINK_TRANSPORTS:
            suffix = f"_{transport}"
            lines += ["", f"robot link over {transport}, 1 kHz, "
                          f"{results['robot_link_seconds']:g} s, seen by the robot: "
                          f"{results['robot_link_states' + suffix]} states, "
                          f"{results['robot_link_sequence_gaps' + suffix]} console packets "
                          f"missing"]
            lines += [_row(name + suffix, results[name + suffix], unit) for name, unit in (
                ("robot_link_latency_us_p50", "us"), ("robot_link_latency_us_p99", "us"),
                ("robot_link_latency_us_p999", "us"), ("robot_link_latency_us_max", "us"),
                ("robot_link_missed_fraction", ""), ("robot_link_late_fraction", ""),
                ("robot_link_unanswered_fraction", ""))]
    if "page_changes" in results:
        lines += ["", f"the page in headless Chromium (software WebGL), {results['page_changes']} "
                      "panel changes a 3D view mode, key press to page frame; the loop's "
                      "rate (10 ms period) from the stream meanwhile"]
        for mode in results["page_modes"]:
            lines += [_row(f"{name}_{mode}", results[f"{name}_{mode}"], unit)
                      for name, unit in (
                          ("page_change_ms_p50", "ms"), ("page_change_ms_p95", "ms"),
                          ("page_loop_rate_hz_min", "Hz"), ("page_scene_frames_per_s", "/s"))]
    return "\n".join(lines)


def _bench(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        return fail(f"--seconds must be positive, got {args.seconds}")
    if args.steps < 100:
        return fail(f"--steps must be at least 100, got {args.steps}")
    if args.page:
        from server.benchmarks.page import available  # Playwright: only when asked
        if (problem := available()) is not None:
            return fail(problem)
    results = run_bench(args.seconds, args.viewers, args.steps, progress=not args.json,
                        robot_link=args.robot_link, page=args.page)
    if args.json:
        print(json.dumps(results))
    else:
        print(format_table(results))
    return 0
