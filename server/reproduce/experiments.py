"""The paper's experiments as a grid of independent twin runs, run over the cores and
aggregated into one JSON-ready results object.

`build_grid` lists the runs (`RunSpec`s for Fig. 4-5, Fig. 4 at both steps and in both
human-caused modes with Fig. 8, Fig. 6, Fig. 7 and Table I, N repeats each, repeat r
with noise seed r), `run_all` runs them on `jobs` processes (`execute`, a `RunOutcome`
each), `aggregate` builds the results object and `reproduce` does it all, claims
included. Units: forces in mN, joints in mm, angles in rad, steps numbered from 1 as in
the paper. Why and how: docs/modules.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from controller.metrics import (
    first_event_end_s,
    recovery_metrics,
    recovery_threshold_mN,
    relative_metrics,
    run_metrics,
)
from controller.scenario import Scenario, load_scenario
from controller.simulation import Sample, run_scenario
from server.reproduce.claims import evaluate_claims, paper_values

FIG4_SCENARIO = "phantom-master-slave"
FIG6_SCENARIO = "phantom-sweep"
TABLE1_SCENARIO = "porcine-sweep"

# Fig. 4 again at the paper's step and the console's, in both human-caused modes (the
# paper's Eq. 3 and the opt-in rcm-shift, docs/assumptions.md): (label, strategy,
# overrides). Reported beside the paper's figure, not claims of it.
FIG4_STEPS_S = (0.1, 0.01)
FIG4_MODES = (("fixed", "fixed", ()), ("adaptive", "adaptive", ()),
              ("rcm-shift", "adaptive", ('controller.human_caused_mode="rcm-shift"',)))

FIG6_LR_VALUES = (1.0, 2.0, 3.0, 4.0)
FIG6_BETA_VALUES_MN = (0.0, 50.0, 100.0, 150.0, 200.0)


@dataclass(frozen=True)
class Table1Config:
    """One compared configuration of Table I: a row label, a strategy and overrides."""

    label: str
    strategy: str
    overrides: tuple[str, ...]
    description: str


# Table I of the paper: l_r = 3, beta = 100 mN, C = 100 %. The literal reading of Eq. 27
# (V = 0.005 C rad/s whatever the motion) is reported beside AIRS (docs/assumptions.md, Protocols).
TABLE1_CONFIGS = (
    Table1Config("adaptive", "adaptive", ("l_r=3", "beta_mN=100"),
                 "online RCM adjusting (ours), l_r = 3, beta = 100 mN"),
    Table1Config("airs", "airs", ("airs_C=1.0", "airs_variant=stall", "beta_mN=100"),
                 "AIRS, C = 100 %, motion into force above beta stops (stall reading)"),
    Table1Config("airs-literal", "airs", ("airs_C=1.0", "airs_variant=literal", "beta_mN=100"),
                 "AIRS, C = 100 %, Eq. 27 read literally (V = 0.005 C rad/s)"),
)

ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class RunSpec:
    """One twin run of the grid.

    experiment: "fig4", "fig6" or "table1"; config: the configuration's label within
    the experiment ("fixed", "adaptive", "l_r=2,beta_mN=50", ...).
    step_s, human_caused_mode: the run's step and human-caused mode when the spec sets
    them (applied after the overrides), None for the scenario's own.
    """

    experiment: str
    config: str
    scenario: str
    overrides: tuple[str, ...]
    strategy: str
    seed: int
    keep_trace: bool
    step_s: float | None = None
    human_caused_mode: str | None = None

    @property
    def scenario_overrides(self) -> tuple[str, ...]:
        """The overrides the run's scenario is loaded with: the spec's, then its step
        and human-caused mode if set."""
        out = self.overrides
        if self.step_s is not None:
            out = (*out, f"run.step_s={self.step_s!r}")
        if self.human_caused_mode is not None:
            out = (*out, f'controller.human_caused_mode="{self.human_caused_mode}"')
        return out


@dataclass(frozen=True)
class RunOutcome:
    """What a worker sends back: the run's metrics and, if asked for, its traces.

    trace arrays have one row per step: force_norm_mN (n), force_abc_mN (n, 3, sensor
    frame), q_mm (n, 5), theta_rad (n, 2), master (n, 3: theta1, theta2 in rad/s,
    insertion in mm/s).
    """

    spec: RunSpec
    metrics: dict[str, Any]
    trace: dict[str, np.ndarray] | None


def build_grid(repeats: int) -> list[RunSpec]:
    """Every run of the reproduction, N repeats (seeds 0..N-1) of each configuration."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    specs: list[RunSpec] = []
    for seed in range(repeats):
        for strategy in ("fixed", "adaptive"):
            specs.append(RunSpec("fig4", strategy, FIG4_SCENARIO, (), strategy, seed, True))
        for step_s in FIG4_STEPS_S:
            for label, strategy, overrides in FIG4_MODES:
                specs.append(RunSpec("fig4-steps", f"{label}@{step_s:g}", FIG4_SCENARIO,
                                     (*overrides, f"run.step_s={step_s!r}"), strategy, seed,
                                     True))
        specs.append(RunSpec("fig6", "fixed", FIG6_SCENARIO, (), "fixed", seed, False))
        for l_r in FIG6_LR_VALUES:
            for beta in FIG6_BETA_VALUES_MN:
                overrides = (f"l_r={l_r}", f"beta_mN={beta}")
                specs.append(RunSpec("fig6", ",".join(overrides), FIG6_SCENARIO, overrides,
                                     "adaptive", seed, False))
        specs.append(RunSpec("table1", "fixed", TABLE1_SCENARIO, (), "fixed", seed, True))
        for config in TABLE1_CONFIGS:
            specs.append(RunSpec("table1", config.label, TABLE1_SCENARIO, config.overrides,
                                 config.strategy, seed, True))
    return specs


# Scenarios kept loaded per process: a grid's configurations, up to this many.
SCENARIO_CACHE = 1024


@lru_cache(maxsize=SCENARIO_CACHE)
def cached_scenario(name: str, overrides: tuple[str, ...]) -> Scenario:
    """A scenario loaded once a configuration per process, not once a run: the parent's
    check before a grid runs fills it, and local workers inherit it as they fork; any
    other worker (a Dask one) loads each configuration once for all its seeds."""
    return load_scenario(name, list(overrides))


def _trace(samples: Sequence[Sample]) -> dict[str, np.ndarray]:
    return {
        "force_norm_mN": np.array([s.tau_norm_mN for s in samples]),
        "force_abc_mN": np.array([s.tau_abc_mN for s in samples]),
        "q_mm": np.array([s.q_mm for s in samples]),
        "theta_rad": np.array([s.theta_rad for s in samples]),
        "master": np.array([[*s.master.theta_rad_s, s.master.insertion_mm_s]
                            for s in samples]),
        "t_s": np.array([s.t_s for s in samples]),
        "gimbal_a_mm": np.array([s.gimbal_a_mm for s in samples]),
        "tip_mm": np.array([s.tip_mm for s in samples]),
        "trocar_mm": np.array([s.trocar_mm for s in samples]),
    }


def execute(spec: RunSpec) -> RunOutcome:
    """Run one spec (in a worker process) and keep what the aggregation needs."""
    scenario = cached_scenario(spec.scenario, spec.scenario_overrides)
    samples = run_scenario(scenario, spec.strategy, spec.seed)
    return RunOutcome(spec, run_metrics(samples),
                      _trace(samples) if spec.keep_trace else None)


# A local worker takes its runs this many at a time (fewer if the grid is small): a run
# of the phantom's 80 steps takes 6-15 ms, and one task a run kept the parent's queue
# handling in the way (docs/modules.md, server.reproduce.experiments).
MAX_CHUNK = 16
# Chunks a worker gets at the least, so the last ones finish together.
CHUNKS_PER_JOB = 8


def chunk_size(total: int, jobs: int) -> int:
    """How many runs a local worker takes at a time for `total` runs on `jobs`."""
    return max(1, min(MAX_CHUNK, total // (jobs * CHUNKS_PER_JOB)))


def run_chunk(work: Callable[[RunSpec], RunOutcome],
              specs: Sequence[RunSpec]) -> list[RunOutcome]:
    """`work` over some specs in one worker, in order."""
    return [work(spec) for spec in specs]


def run_all(specs: Sequence[RunSpec], jobs: int,
            progress: ProgressCallback | None = None,
            work: Callable[[RunSpec], RunOutcome] = execute) -> list[RunOutcome]:
    """Run every spec through `work` (a module-level function: it goes to the workers),
    on `jobs` processes (1: in this process), `chunk_size` runs a task; outcomes in spec
    order.

    progress(done, total) is called after each finished run (or chunk of runs).
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    total = len(specs)
    report = progress or (lambda done, total: None)
    if jobs == 1:
        outcomes = []
        for index, spec in enumerate(specs):
            outcomes.append(work(spec))
            report(index + 1, total)
        return outcomes
    size = chunk_size(total, jobs)
    starts = range(0, total, size)
    chunks: list[list[RunOutcome]] = [[] for _ in starts]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_chunk, work, specs[start:start + size]): index
                   for index, start in enumerate(starts)}
        try:
            done = 0
            for future in as_completed(futures):
                chunk = future.result()
                chunks[futures[future]] = chunk
                done += len(chunk)
                report(done, total)
        except BaseException:
            # Ctrl-C or a failed run: do not start the queued runs.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return [outcome for chunk in chunks for outcome in chunk]


# --- aggregation -------------------------------------------------------------------


def spread(values: Sequence[float]) -> dict[str, Any]:
    """Mean, min, max and standard deviation over repeats, plus the values (seed order)."""
    array = np.asarray(values, dtype=float)
    return {"mean": float(array.mean()), "min": float(array.min()),
            "max": float(array.max()), "std": float(array.std()),
            "values": [float(v) for v in array]}


def band(series: Sequence[np.ndarray]) -> dict[str, list[float]]:
    """Per-step mean, min and max over repeats of one signal.

    Runs of different lengths (a sweep may end a step earlier in one repeat) are
    padded; each step's statistics use the repeats that reached that step.
    """
    length = max(len(s) for s in series)
    stacked = np.full((len(series), length), np.nan)
    for row, values in enumerate(series):
        stacked[row, :len(values)] = values
    return {"mean": np.nanmean(stacked, axis=0).tolist(),
            "min": np.nanmin(stacked, axis=0).tolist(),
            "max": np.nanmax(stacked, axis=0).tolist()}


def _select(outcomes: Sequence[RunOutcome], experiment: str,
            config: str) -> list[RunOutcome]:
    chosen = [o for o in outcomes if o.spec.experiment == experiment and o.spec.config == config]
    return sorted(chosen, key=lambda o: o.spec.seed)


def _relative_per_seed(runs: Sequence[RunOutcome],
                       fixed: Sequence[RunOutcome]) -> list[dict[str, float]]:
    fixed_by_seed = {o.spec.seed: o.metrics for o in fixed}
    return [relative_metrics(o.metrics, fixed_by_seed[o.spec.seed]) for o in runs]


def rotation_window(scenario: Scenario) -> tuple[int, int]:
    """The samples the scenario's first eye rotation shows in, as 0-based indices
    [first, end): first is the first sample that sees the eye partly turned, end - 1 the
    first sample that sees it fully turned. Sample k is taken at t = k * step_s.
    """
    if not scenario.events:
        raise ValueError(f"scenario {scenario.name} has no eye rotation; Fig. 4 needs one")
    event = scenario.events[0]

    def progress(index: int) -> float:
        if event.duration_s == 0:
            return 1.0 if index * scenario.step_s >= event.start_s - 1e-9 else 0.0
        return (index * scenario.step_s - event.start_s) / event.duration_s

    first = math.floor(event.start_s / scenario.step_s)
    while progress(first) <= 1e-9:
        first += 1
    complete = first
    while progress(complete) < 1.0 - 1e-9:
        complete += 1
    return first, complete + 1


def _fig4_summary(force_norm: np.ndarray, first: int, end: int) -> dict[str, float]:
    """The numbers the paper quotes from Fig. 4, for one run (forces in mN): before the
    rotation (samples [0, first)), at the first sample after it (end) and after it."""
    if not 0 < first < end < len(force_norm):
        raise ValueError(f"{FIG4_SCENARIO}: the eye rotation (samples {first}..{end - 1}) "
                         f"must start after the first step and end before the last "
                         f"({len(force_norm)} steps)")
    return {
        "peak_before_rotation_mN": float(force_norm[:first].max()),
        "mean_before_rotation_mN": float(force_norm[:first].mean()),
        "force_at_rotation_end_mN": float(force_norm[end]),
        "peak_after_rotation_mN": float(force_norm[end:].max()),
        "mean_force_mN": float(force_norm.mean()),
    }


def aggregate_fig4_5(outcomes: Sequence[RunOutcome], overrides: tuple[str, ...] = ()
                     ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fig. 4 (forces) and Fig. 5 (joints, angles, master signal) blocks; overrides: those
    the runs had beyond the experiment's own (a neighbour of the calibration)."""
    scenario = cached_scenario(FIG4_SCENARIO, overrides)
    first, end = rotation_window(scenario)
    fig4_strategies: dict[str, Any] = {}
    fig5_strategies: dict[str, Any] = {}
    summary: dict[str, Any] = {}
    for strategy in ("fixed", "adaptive"):
        runs = _select(outcomes, "fig4", strategy)
        traces = [o.trace for o in runs if o.trace is not None]
        force = {"force_norm_mN": band([t["force_norm_mN"] for t in traces])}
        for column, axis in enumerate("abc"):
            force[f"force_{axis}_mN"] = band([t["force_abc_mN"][:, column] for t in traces])
        fig4_strategies[strategy] = force
        joints = {f"q{j + 1}_mm": band([t["q_mm"][:, j] for t in traces]) for j in range(5)}
        for j in range(2):
            joints[f"theta{j + 1}_rad"] = band([t["theta_rad"][:, j] for t in traces])
        fig5_strategies[strategy] = joints
        per_run = [_fig4_summary(t["force_norm_mN"], first, end) for t in traces]
        summary[strategy] = {key: spread([r[key] for r in per_run]) for key in per_run[0]}
    master = _select(outcomes, "fig4", "fixed")[0].trace
    assert master is not None  # fig4 runs keep their traces
    event = scenario.events[0]
    fig4 = {
        "scenario": scenario.name,
        "step_s": scenario.step_s,
        "eye_rotation": {"first_step": first + 1, "last_step": end,
                         "angle_rad": event.angle_rad, "duration_s": event.duration_s},
        "strategies": fig4_strategies,
        "summary": summary,
    }
    fig5 = {
        "scenario": scenario.name,
        "step_s": scenario.step_s,
        "strategies": fig5_strategies,
        "master": {"theta1_rad_s": master["master"][:, 0].tolist(),
                   "theta2_rad_s": master["master"][:, 1].tolist(),
                   "insertion_mm_s": master["master"][:, 2].tolist()},
    }
    return fig4, fig5


def aggregate_fig4_steps(outcomes: Sequence[RunOutcome]) -> dict[str, Any]:
    """Fig. 4's |tau| at each of FIG4_STEPS_S in each of FIG4_MODES: the band over time
    and, per run, the recovery after the rotation (to beta + c)."""
    steps = []
    for step_s in FIG4_STEPS_S:
        scenario = cached_scenario(FIG4_SCENARIO, (f"run.step_s={step_s!r}",))
        end_s = first_event_end_s(scenario)
        configs = {}
        for label, _, _ in FIG4_MODES:
            runs = _select(outcomes, "fig4-steps", f"{label}@{step_s:g}")
            traces = [o.trace for o in runs if o.trace is not None]
            recoveries = [recovery_metrics(t["force_norm_mN"], t["t_s"], end_s,
                                           recovery_threshold_mN(scenario)) for t in traces]
            configs[label] = {
                "force_norm_mN": band([t["force_norm_mN"] for t in traces]),
                "recovery": {key: [r[key] for r in recoveries]
                             for key in ("force_at_rotation_end_mN", "recovery_s",
                                         "peak_force_after_mN")}}
        steps.append({"step_s": step_s, "t_s": traces[0]["t_s"].tolist(),
                      "rotation_s": [scenario.events[0].start_s, end_s],
                      "recovery_threshold_mN": recovery_threshold_mN(scenario),
                      "configs": configs})
    return {"scenario": FIG4_SCENARIO, "steps": steps}


def aggregate_fig8(outcomes: Sequence[RunOutcome]) -> dict[str, Any]:
    """Fig. 8: the tool (gimbal A to tip) and the trocar over the master-slave run at the
    paper's step, seed 0, in each of FIG4_MODES."""
    configs = {}
    for label, _, _ in FIG4_MODES:
        trace = _select(outcomes, "fig4-steps", f"{label}@{FIG4_STEPS_S[0]:g}")[0].trace
        assert trace is not None  # fig4-steps runs keep their traces
        configs[label] = {key: trace[key].tolist()
                          for key in ("gimbal_a_mm", "tip_mm", "trocar_mm")}
    return {"scenario": FIG4_SCENARIO, "step_s": FIG4_STEPS_S[0], "seed": 0,
            "configs": configs}


def aggregate_fig6(outcomes: Sequence[RunOutcome]) -> tuple[list[dict[str, Any]],
                                                            dict[str, Any]]:
    """Fig. 6 rows (one per l_r, beta) and the fixed reference on the same sweep."""
    fixed = _select(outcomes, "fig6", "fixed")
    rows = []
    for l_r in FIG6_LR_VALUES:
        for beta in FIG6_BETA_VALUES_MN:
            runs = _select(outcomes, "fig6", f"l_r={l_r},beta_mN={beta}")
            force = spread([o.metrics["mean_force_mN"] for o in runs])
            relative = _relative_per_seed(runs, fixed)
            rows.append({
                "l_r": l_r, "beta_mN": beta,
                "mean_force_mN": force["mean"], "min_force_mN": force["min"],
                "max_force_mN": force["max"], "std_force_mN": force["std"],
                "force_per_repeat_mN": force["values"],
                "force_reduction_pct": float(np.mean([r["force_reduction_pct"]
                                                      for r in relative])),
                "angle_range_pct": float(np.mean([r["angle_range_pct"] for r in relative])),
                "steps": float(np.mean([o.metrics["steps"] for o in runs])),
                "repeats": len(runs),
            })
    fixed_force = spread([o.metrics["mean_force_mN"] for o in fixed])
    reference = {"mean_force_mN": fixed_force["mean"], "min_force_mN": fixed_force["min"],
                 "max_force_mN": fixed_force["max"],
                 "steps": float(np.mean([o.metrics["steps"] for o in fixed])),
                 "repeats": len(fixed)}
    return rows, reference


def aggregate_table1(outcomes: Sequence[RunOutcome]) -> tuple[list[dict[str, Any]],
                                                              dict[str, Any], dict[str, Any]]:
    """Table I rows, the fixed baseline's metrics and the Fig. 7 force bands."""
    fixed = _select(outcomes, "table1", "fixed")
    rows = []
    fig7: dict[str, Any] = {"scenario": TABLE1_SCENARIO,
                            "step_s": cached_scenario(TABLE1_SCENARIO, ()).step_s,
                            "strategies": {}}
    for config in (None, *TABLE1_CONFIGS):
        label = "fixed" if config is None else config.label
        runs = _select(outcomes, "table1", label)
        fig7["strategies"][label] = {
            "force_norm_mN": band([o.trace["force_norm_mN"] for o in runs
                                   if o.trace is not None]),
            "steps": spread([o.metrics["steps"] for o in runs]),
        }
        if config is None:
            continue
        relative = _relative_per_seed(runs, fixed)
        reduction = spread([r["force_reduction_pct"] for r in relative])
        angle = spread([r["angle_range_pct"] for r in relative])
        scenario = cached_scenario(TABLE1_SCENARIO, config.overrides)
        rows.append({
            "strategy": config.label,
            "description": config.description,
            "l_r": scenario.controller.l_r if config.strategy == "adaptive" else None,
            "beta_mN": scenario.controller.beta_mN,
            "airs_C": scenario.controller.airs_C if config.strategy == "airs" else None,
            "airs_variant": scenario.controller.airs_variant
            if config.strategy == "airs" else None,
            "force_reduction_pct": reduction["mean"],
            "force_reduction_min_pct": reduction["min"],
            "force_reduction_max_pct": reduction["max"],
            "angle_range_pct": angle["mean"],
            "angle_range_min_pct": angle["min"],
            "angle_range_max_pct": angle["max"],
            "mean_force_mN": float(np.mean([o.metrics["mean_force_mN"] for o in runs])),
            "steps": float(np.mean([o.metrics["steps"] for o in runs])),
            "repeats": len(runs),
        })
    baseline = {
        "mean_force_mN": float(np.mean([o.metrics["mean_force_mN"] for o in fixed])),
        "steps": float(np.mean([o.metrics["steps"] for o in fixed])),
        "theta1_range_rad": float(np.mean([o.metrics["theta1_range_rad"] for o in fixed])),
        "theta2_range_rad": float(np.mean([o.metrics["theta2_range_rad"] for o in fixed])),
        "repeats": len(fixed),
    }
    return rows, baseline, fig7


def scenario_summary(name: str) -> dict[str, Any]:
    """The constants of a built-in scenario that shape the results (for the report)."""
    scenario = cached_scenario(name, ())
    return {
        "description": scenario.description,
        "step_s": scenario.step_s,
        "controller": scenario.controller.to_dict(),
        "plant": asdict(scenario.plant),
        "master": asdict(scenario.master),
        "rbf": asdict(scenario.rbf),
    }


def aggregate(outcomes: Sequence[RunOutcome], repeats: int, jobs: int,
              elapsed_s: float) -> dict[str, Any]:
    """The results object (see report.py for how each block is presented)."""
    fig4, fig5 = aggregate_fig4_5(outcomes)
    fig6, fig6_fixed = aggregate_fig6(outcomes)
    table1, table1_fixed, fig7 = aggregate_table1(outcomes)
    return {
        "meta": {
            "repeats": repeats, "seeds": list(range(repeats)), "jobs": jobs,
            "runs": len(outcomes), "elapsed_s": elapsed_s,
            "scenarios": {name: scenario_summary(name)
                          for name in (FIG4_SCENARIO, FIG6_SCENARIO, TABLE1_SCENARIO)},
        },
        "fig4": fig4,
        "fig4_steps": aggregate_fig4_steps(outcomes),
        "fig5": fig5,
        "fig8": aggregate_fig8(outcomes),
        "fig6": fig6,
        "fig6_fixed": fig6_fixed,
        "fig7": fig7,
        "table1": table1,
        "table1_fixed": table1_fixed,
    }


def reproduce(repeats: int, jobs: int, progress: ProgressCallback | None = None
              ) -> dict[str, Any]:
    """Run the whole reproduction and return the results object, claims included.

    Raises ScenarioError (before running anything) if a built-in scenario does not load.
    """
    specs = build_grid(repeats)
    # Load every configuration here first: a broken scenario fails before any run starts.
    for scenario, overrides in dict.fromkeys((s.scenario, s.scenario_overrides)
                                             for s in specs):
        cached_scenario(scenario, overrides)
    start = time.monotonic()
    outcomes = run_all(specs, jobs, progress)
    results = aggregate(outcomes, repeats, jobs, time.monotonic() - start)
    results["paper"] = paper_values()
    results["claims"] = evaluate_claims(results)
    return results
