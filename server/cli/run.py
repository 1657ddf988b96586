"""`rcm-console run` and `rcm-console scenarios`: headless runs of the twin."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from controller.params import STRATEGIES
from controller.scenario import (
    ScenarioError,
    builtin_names,
    load_scenario,
    scenario_text,
)
from server.cli.common import ArgumentParser, fail


def register(subparsers: argparse._SubParsersAction) -> None:
    run = subparsers.add_parser("run", help="run a scenario headless, faster than real time")
    run.add_argument("--scenario", required=True, help="built-in name or path to a .toml file")
    run.add_argument("--strategy", choices=STRATEGIES, default=None,
                     help="override the scenario's strategy")
    run.add_argument("--seed", type=int, default=None, help="noise seed (default: scenario's)")
    run.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="KEY=VALUE", help="override a scenario value, e.g. beta_mN=50")
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.add_argument("--record", metavar="FILE.mcap", default=None,
                     help="record every sample to an MCAP file")
    run.set_defaults(handler=_run)

    scenarios = subparsers.add_parser("scenarios", help="list or print built-in scenarios")
    sub = scenarios.add_subparsers(dest="scenarios_command", required=True,
                                   metavar="{list,show}", parser_class=ArgumentParser)
    sub.add_parser("list", help="list built-in scenarios").set_defaults(handler=_list)
    show = sub.add_parser("show", help="print a scenario's TOML")
    show.add_argument("name")
    show.set_defaults(handler=_show)


def _run(args: argparse.Namespace) -> int:
    # Imported here so that `--help` and argument errors stay fast.
    from controller.metrics import summary_metrics
    from controller.simulation import run_scenario

    if args.seed is not None and args.seed < 0:
        return fail(f"--seed must be a non-negative integer, got {args.seed}")
    try:
        scenario = load_scenario(args.scenario, args.overrides)
    except ScenarioError as exc:
        return fail(str(exc))
    strategy = args.strategy or scenario.controller.strategy
    seed = scenario.seed if args.seed is None else args.seed
    samples = run_scenario(scenario, strategy, seed)
    metrics = summary_metrics(scenario, strategy, seed, samples)
    if args.record:
        from sessions.recording import RecordingError, record_run

        try:
            record_run(args.record, scenario, strategy, seed, samples)
        except RecordingError as exc:
            return fail(str(exc))
        metrics["recording"] = args.record
    if "recovery_note" in metrics:  # a metric about an event that did not happen
        sys.stderr.write(f"rcm-console: warning: {metrics['recovery_note']}\n")
    if args.json:
        print(json.dumps(metrics))
    else:
        print(format_summary(metrics))
    return 0


def _mN(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} mN"


def _recovery_lines(m: dict[str, Any]) -> list[str]:
    """The recovery after the first eye rotation (`controller.metrics.recovery_metrics`)."""
    lines = [f"  peak after event   {_mN(m['peak_force_after_mN'])}",
             f"  |tau| at its end   {_mN(m['force_at_rotation_end_mN'])}, then "
             f"{_mN(m['force_1_step_after_mN'])}, {_mN(m['force_2_steps_after_mN'])}"]
    if "recovery_steps" in m:
        steps = m["recovery_steps"]
        lines.append(f"  back to <= {m['recovery_threshold_mN']:g} mN  " + (
            "never" if steps is None else f"{steps} steps ({m['recovery_s']:.2f} s) after "
                                          "its end"))
    return lines


def format_summary(m: dict[str, Any]) -> str:
    lines = [
        f"scenario {m['scenario']}  strategy {m['strategy']}  seed {m['seed']}",
        f"  steps              {m['steps']} ({m['duration_s']:.1f} s simulated)",
        f"  mean |tau|         {m['mean_force_mN']:.1f} mN",
        f"  peak |tau|         {m['peak_force_mN']:.1f} mN",
    ]
    if "recording" in m:
        lines.append(f"  recorded to        {m['recording']}")
    if "peak_force_after_mN" in m:
        lines += _recovery_lines(m)
    lines += [
        f"  theta1 range       {m['theta1_range_rad']:.4f} rad",
        f"  theta2 range       {m['theta2_range_rad']:.4f} rad",
        "  mean RCM error     " + ("n/a (a robot does not know the true trocar)"
                                  if m["mean_rcm_error_mm"] is None else
                                  f"{m['mean_rcm_error_mm']:.3f} mm (lateral, at the trocar)"),
        f"  learning steps     {m['learning_steps']} (robot-caused {m['robot_caused_steps']},"
        f" human-caused {m['human_caused_steps']}); rcm-shift steps {m['rcm_shift_steps']}",
    ]
    return "\n".join(lines)


def _list(args: argparse.Namespace) -> int:
    for name in builtin_names():
        scenario = load_scenario(name)
        print(f"{name:24s} {scenario.description}")
    return 0


def _show(args: argparse.Namespace) -> int:
    try:
        sys.stdout.write(scenario_text(args.name))
    except ScenarioError as exc:
        return fail(str(exc))
    return 0
