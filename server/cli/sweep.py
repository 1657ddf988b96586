"""`rcm-console sweep`: one scenario over a grid of scenario keys, seeds and strategies,
on local worker processes or a Dask cluster (--backend); writes runs.csv, runs.parquet,
summary.json and heatmaps into --out."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from server.cli.batch import ProgressBar, add_out_and_jobs, out_and_jobs_problem
from server.cli.common import fail

DEFAULT_OUT = "out/sweep"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep", help="run a scenario over a grid of keys, seeds and strategies",
        description="Run a scenario once for every combination of --grid values, seed and "
                    "strategy; write runs.csv and runs.parquet (one row a run: every swept "
                    "value and every metric, the recovery after the eye rotation "
                    "included), summary.json "
                    "(mean, min, max over the seeds) and a heatmap per --plot.")
    parser.add_argument("--scenario", required=True, help="built-in name or .toml path")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=VALUES",
                        help="a swept key, as --set names it: key=v1,v2,... or key=lo:hi:n "
                             "(n values, both ends included); repeat for more keys")
    parser.add_argument("--seeds", default="0", help="seeds: 0-4 or 0,3,7 (default: 0)")
    parser.add_argument("--strategy", default="adaptive",
                        help="strategies, comma-separated (default: adaptive)")
    parser.add_argument("--plot", action="append", default=[], metavar="METRIC:KEY1,KEY2",
                        help="a heatmap of METRIC (mean over seeds) over two swept keys")
    add_out_and_jobs(parser, DEFAULT_OUT, "worker processes of --backend local (default: "
                                          "the number of cores)")
    parser.add_argument("--backend", default="local", metavar="local|dask",
                        help="where the runs execute: local worker processes (default) or "
                             "the workers of a Dask cluster (needs --scheduler and the "
                             "'cluster' extra)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="the Dask scheduler's address, with --backend dask")
    parser.set_defaults(handler=_sweep)


def _plots(texts: list[str], keys: list[str]) -> list[tuple[str, str, str]]:
    plots = []
    for text in texts:
        metric, _, pair = text.partition(":")
        names = pair.split(",")
        if not metric or len(names) != 2 or any(n not in keys for n in names):
            raise ValueError(f"--plot {text!r} must be METRIC:KEY1,KEY2 with two swept keys "
                             f"({', '.join(keys) or 'none swept'})")
        plots.append((metric, names[0], names[1]))
    return plots


def _sweep(args: argparse.Namespace) -> int:
    from server.reproduce.backends import BackendError, open_backend
    from server.reproduce.sweep import (
        SweepError,
        parse_grid,
        parse_seeds,
        parse_strategies,
        run_specs,
        sweep_specs,
        write_sweep,
    )

    problem = out_and_jobs_problem(args)
    if problem:
        return fail(problem)
    out = Path(args.out)
    try:
        axes = [parse_grid(text) for text in args.grid]
        seeds = parse_seeds(args.seeds)
        strategies = parse_strategies(args.strategy)
        plots = _plots(args.plot, [axis.key for axis in axes])
        specs = sweep_specs(args.scenario, axes, seeds, strategies)
    except (SweepError, ValueError) as exc:
        return fail(str(exc))
    try:
        with open_backend(args.backend, args.jobs, args.scheduler) as runner:
            started = time.perf_counter()
            table = run_specs(specs, axes, runner, ProgressBar(sys.stderr, label="sweep"))
            elapsed_s = time.perf_counter() - started
    except BackendError as exc:
        return fail(str(exc))
    metrics = {name for row in table for name in row}
    missing = [metric for metric, _, _ in plots if metric not in metrics]
    if missing:
        return fail(f"--plot: no metric {missing[0]!r}; the table has "
                    f"{', '.join(sorted(metrics))}")
    setup = {"scenario": args.scenario, "grid": {a.key: list(a.values) for a in axes},
             "seeds": list(seeds), "strategies": list(strategies),
             "backend": args.backend, "workers": runner.where}
    try:
        written = write_sweep(out, table, axes, setup, elapsed_s)
        if plots:
            # Only with --plot: matplotlib takes a second to import.
            from server.reproduce.heatmap import heatmap
            written += [heatmap(out, table, *plot) for plot in plots]
    except OSError as exc:
        return fail(f"cannot write into --out {out}: {exc}")
    print(f"{len(specs)} runs in {elapsed_s:.1f} s on {runner.where}; wrote "
          + ", ".join(str(p) for p in written))
    return 0
