"""A sweep: one scenario run over a grid of scenario keys, seeds and strategies.

`parse_grid` reads `key=v1,v2,...` or `key=lo:hi:n`, `parse_seeds` `0-4` or `0,3,7`;
`sweep_specs` makes one `RunSpec` a combination, `run_sweep` runs them on a backend's
workers (server.reproduce.backends: local processes or a Dask cluster) with the recovery
metrics (`summary_metrics`), and `write_sweep` writes the table (runs.csv and
runs.parquet, one row a run: every swept value and every metric a column) and
summary.json; server.reproduce.heatmap draws a metric over two swept keys.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from controller.metrics import summary_metrics
from controller.params import STRATEGIES
from controller.scenario import ScenarioError, parse_override
from controller.simulation import run_scenario
from server.reproduce.backends import Runner
from server.reproduce.experiments import (
    ProgressCallback,
    RunOutcome,
    RunSpec,
    cached_scenario,
)

# A grid bigger than this is refused (a typo of `0:1:100000` would run for hours).
MAX_RUNS = 100_000


class SweepError(ValueError):
    """A bad grid, seed list or strategy: the message, one line, names it."""


@dataclass(frozen=True)
class Axis:
    """One swept scenario key and its values, as `--set` takes them."""

    key: str
    values: tuple[Any, ...]


def parse_grid(text: str) -> Axis:
    """`key=v1,v2,...` (each value as `--set` reads it) or `key=lo:hi:n` (n values from lo
    to hi, both included)."""
    if "=" not in text:
        raise SweepError(f"--grid {text!r} must look like key=v1,v2 or key=lo:hi:n")
    key, values_text = (part.strip() for part in text.split("=", 1))
    if not key or not values_text:
        raise SweepError(f"--grid {text!r} must name a key and its values")
    parts = values_text.split(":")
    if len(parts) == 3:
        try:
            low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError as exc:
            raise SweepError(f"--grid {text!r}: lo:hi:n takes two numbers and a count") \
                from exc
        if count < 1 or not (math.isfinite(low) and math.isfinite(high)):
            raise SweepError(f"--grid {text!r}: n must be >= 1 and lo, hi finite")
        return Axis(key, tuple(float(v) for v in np.linspace(low, high, count)))
    values = tuple(parse_override(f"{key}={v.strip()}")[1] for v in values_text.split(","))
    return Axis(key, values)


def parse_seeds(text: str) -> tuple[int, ...]:
    """`0-4` (both included) or `0,3,7`."""
    try:
        if "-" in text and "," not in text:
            first, last = (int(v) for v in text.split("-", 1))
            seeds = tuple(range(first, last + 1))
        else:
            seeds = tuple(int(v) for v in text.split(","))
    except ValueError as exc:
        raise SweepError(f"--seeds {text!r} must look like 0-4 or 0,3,7") from exc
    if not seeds or min(seeds) < 0:
        raise SweepError(f"--seeds {text!r} must give non-negative seeds")
    return seeds


def parse_strategies(text: str) -> tuple[str, ...]:
    strategies = tuple(s.strip() for s in text.split(","))
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        raise SweepError(f"unknown strategy {unknown[0]!r}; choose from "
                         f"{', '.join(STRATEGIES)}")
    return strategies


def _override(key: str, value: Any) -> str:
    """`key=value` as `--set` reads it back (strings quoted, as TOML)."""
    return f"{key}={json.dumps(value) if isinstance(value, str) else repr(value)}"


def sweep_specs(scenario: str, axes: Sequence[Axis], seeds: Sequence[int],
                strategies: Sequence[str]) -> list[RunSpec]:
    """One spec a combination, each checked by loading its scenario (SweepError names
    the first that does not load)."""
    combinations = list(itertools.product(*(axis.values for axis in axes)))
    total = len(combinations) * len(seeds) * len(strategies)
    if total > MAX_RUNS:
        raise SweepError(f"the grid makes {total} runs; at most {MAX_RUNS}")
    specs = []
    for values in combinations:
        overrides = tuple(_override(axis.key, value)
                          for axis, value in zip(axes, values, strict=True))
        try:
            cached_scenario(scenario, overrides)
        except ScenarioError as exc:
            raise SweepError(str(exc)) from exc
        for strategy in strategies:
            for seed in seeds:
                specs.append(RunSpec("sweep", ",".join(overrides), scenario, overrides,
                                     strategy, seed, False))
    return specs


def execute_with_recovery(spec: RunSpec) -> RunOutcome:
    """One run (in a worker process): `summary_metrics`, with the recovery."""
    scenario = cached_scenario(spec.scenario, spec.scenario_overrides)
    samples = run_scenario(scenario, spec.strategy, spec.seed)
    return RunOutcome(spec, summary_metrics(scenario, spec.strategy, spec.seed, samples),
                      None)


def rows(outcomes: Sequence[RunOutcome], axes: Sequence[Axis]) -> list[dict[str, Any]]:
    """The table: one row a run, the swept values then every metric."""
    table = []
    for outcome in outcomes:
        swept = {axis.key: parse_override(text)[1]
                 for axis, text in zip(axes, outcome.spec.overrides, strict=True)}
        metrics = {k: v for k, v in outcome.metrics.items()
                   if k not in ("scenario", "strategy", "seed")}
        table.append({"scenario": outcome.spec.scenario, "strategy": outcome.spec.strategy,
                      "seed": outcome.spec.seed, **swept, **metrics})
    return table


def run_sweep(scenario: str, axes: Sequence[Axis], seeds: Sequence[int],
              strategies: Sequence[str], runner: Runner,
              progress: ProgressCallback | None = None) -> list[dict[str, Any]]:
    """Every run of the grid on the runner's workers (server.reproduce.backends); the
    table's rows, in grid order."""
    return run_specs(sweep_specs(scenario, axes, seeds, strategies), axes, runner, progress)


def run_specs(specs: Sequence[RunSpec], axes: Sequence[Axis], runner: Runner,
              progress: ProgressCallback | None = None) -> list[dict[str, Any]]:
    """`run_sweep` of specs already made (and checked) by `sweep_specs`."""
    return rows(runner.run(specs, execute_with_recovery, progress), axes)


def summarise(table: Sequence[dict[str, Any]], axes: Sequence[Axis]) -> list[dict[str, Any]]:
    """Per combination of swept values and strategy: each numeric metric's mean, min and
    max over the seeds (None values left out, and counted)."""
    keys = ["strategy", *(axis.key for axis in axes)]
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in table:
        groups.setdefault(tuple(json.dumps(row[k]) for k in keys), []).append(row)
    out = []
    for members in groups.values():
        entry: dict[str, Any] = {k: members[0][k] for k in keys}
        entry["runs"] = len(members)
        for name, value in members[0].items():
            if name in keys or name in ("scenario", "seed") or isinstance(value, str | bool):
                continue
            values = [m[name] for m in members if isinstance(m.get(name), int | float)]
            entry[name] = None if not values else {
                "mean": float(np.mean(values)), "min": float(np.min(values)),
                "max": float(np.max(values)), "missing": len(members) - len(values)}
        out.append(entry)
    return out


def write_sweep(out: Path, table: Sequence[dict[str, Any]], axes: Sequence[Axis],
                setup: dict[str, Any], elapsed_s: float) -> list[Path]:
    """runs.csv, runs.parquet (the same rows and columns, typed) and summary.json; the
    paths."""
    out.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for row in table:
        columns += [k for k in row if k not in columns]
    written = [out / "runs.csv", out / "runs.parquet", out / "summary.json"]
    with open(written[0], "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in table:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in columns})
    pq.write_table(parquet_table(table, columns), written[1])
    summary = {**setup, "runs": len(table), "elapsed_s": elapsed_s,
               "columns": columns, "combinations": summarise(table, axes)}
    written[2].write_text(json.dumps(summary, indent=1, allow_nan=False), encoding="utf-8")
    return written


def parquet_table(table: Sequence[dict[str, Any]], columns: Sequence[str]) -> pa.Table:
    """The rows as an Arrow table: a column each, its type from its values (int64 for
    integers, float64 for numbers with a float among them, string, bool); a value a row
    does not have, or None, is null (the CSV's empty cell)."""
    return pa.table({name: pa.array([row.get(name) for row in table]) for name in columns})
