"""How the eye-rotation recovery holds up away from the calibration: the phantom's
master-slave run (Fig. 4) with one condition changed at a time (`variations`), in both
human-caused modes, at the paper's step and the console's, over several seeds; and two
maps over pairs of conditions (`MAPS`). `rcm-console robustness` runs it.

A case passes three checks against the fixed RCM run of the same condition and seed:
|tau| <= beta + c within RECOVERY_WITHIN_S of the rotation's end, force reduction >=
40 % and angle range >= 90 %. Why and the results: docs/assumptions.md ("rcm-shift").
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.clock import TIME_TOLERANCE_S
from controller.metrics import relative_metrics
from controller.params import HUMAN_CAUSED_MODES
from server.reproduce.claims import ADAPTIVE_MIN_ANGLE_RANGE_PCT, ADAPTIVE_MIN_REDUCTION_PCT
from server.reproduce.experiments import (
    ProgressCallback,
    RunOutcome,
    RunSpec,
    cached_scenario,
    run_all,
)
from server.reproduce.heatmap import heatmap
from server.reproduce.sweep import execute_with_recovery

SCENARIO = "phantom-master-slave"
STEPS_S = (0.1, 0.01)
# "Within 2 steps (0.2 s)": the paper's Fig. 4 back below 200 mN one step after the
# rotation, with one step of slack; in seconds, so that it means the same at 10 ms.
RECOVERY_WITHIN_S = 0.2
DIAGONAL = (math.sqrt(0.5), math.sqrt(0.5), 0.0)
EYE_AXES = {"x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0),
            "-y": (0.0, -1.0, 0.0), "diagonal": DIAGONAL}
EYE_STIFFNESS_MNMM_PER_RAD = 338000.0


@dataclass(frozen=True)
class Variation:
    """One condition changed from the calibration: its name, value and overrides."""

    condition: str
    value: str
    overrides: tuple[str, ...]


def _master(theta1_scale: float, theta2_scale: float) -> tuple[str, ...]:
    """The scenario's master script with theta1 scaled and theta2 made a multiple of it."""
    rates = [segment.theta1_rad_s for segment in cached_scenario(SCENARIO, ()).master.segments]
    return tuple(override for index, rate in enumerate(rates) for override in (
        f"master.segments.{index}.theta1_rad_s={theta1_scale * rate!r}",
        f"master.segments.{index}.theta2_rad_s={theta2_scale * rate!r}"))


def variations() -> tuple[Variation, ...]:
    """The calibration, then each condition of the issue's list changed alone."""
    out = [Variation("calibration", "as in the scenario", ())]
    out += [Variation("eye-rotation axis", name, (f"events.0.axis={list(axis)}",))
            for name, axis in EYE_AXES.items() if name != "x"]
    out += [Variation("eye-rotation angle", name, (f"events.0.angle_rad={angle!r}",))
            for name, angle in (("pi/36", math.pi / 36), ("pi/24", math.pi / 24),
                                ("pi/12", math.pi / 12))]
    out += [Variation("tissue stiffness", f"x{factor:g}", (
        f"eye.rotational_stiffness_mNmm_per_rad={factor * EYE_STIFFNESS_MNMM_PER_RAD!r}",))
        for factor in (0.5, 0.75, 1.33, 2.0)]
    out += [Variation("slip force", f"{force:g} mN", (f"eye.slip_force_mN={force!r}",))
            for force in (800.0, 1000.0, 1600.0, 2000.0)]
    # The trocar is 16 mm below gimbal A: the RCM in use 1 mm above it is the calibration.
    out += [Variation("RCM depth error", f"{16.0 - depth:+g} mm",
                      (f"controller.rcm_depth_mm={depth!r}",))
            for depth in (16.5, 16.0, 14.0)]
    out += [Variation("trocar lateral offset", f"0.3 mm {axis}",
                      (f"eye.trocar_mm={offset}",))
            for axis, offset in (("x", [0.3, 0.0, -16.0]), ("y", [0.0, 0.3, -16.0]))]
    out += [Variation("thetadot_max", f"{rate:g} rad/s",
                      (f"controller.thetadot_max_rad_s={rate!r}",))
            for rate in (0.1, 0.2, 0.4, 0.5)]
    out += [Variation("l_r unit", f"{unit:g}", (f"controller.lr_unit_mm_per_mN_rad2={unit!r}",))
            for unit in (1e-4, 3e-4, 5e-4)]
    out += [Variation("master signal", "diagonal", _master(1.0, 1.0)),
            Variation("master signal", "paper's literal 0.005 rad/s", _master(0.1, 0.0))]
    return tuple(out)


@dataclass(frozen=True)
class Map:
    """A robustness map over two conditions: each a name and its (label, value) pairs,
    the value as an override of `key` takes it."""

    name1: str
    key1: str
    values1: tuple[tuple[str, Any], ...]
    name2: str
    key2: str
    values2: tuple[tuple[str, Any], ...]

    @property
    def name(self) -> str:
        return f"{self.name1} x {self.name2}"


def _numbers(values: Sequence[float]) -> tuple[tuple[str, Any], ...]:
    return tuple((f"{value:g}", value) for value in values)


MAPS = (
    Map("thetadot_max", "controller.thetadot_max_rad_s", _numbers((0.1, 0.2, 0.3, 0.4, 0.5)),
        "l_r unit", "controller.lr_unit_mm_per_mN_rad2",
        _numbers((1e-4, 2e-4, 3e-4, 4e-4, 5e-4))),
    Map("eye-rotation axis", "events.0.axis",
        tuple((name, list(axis)) for name, axis in EYE_AXES.items()),
        "tissue stiffness", "eye.rotational_stiffness_mNmm_per_rad",
        tuple((f"x{f:g}", f * EYE_STIFFNESS_MNMM_PER_RAD) for f in (0.5, 0.75, 1.0, 1.5, 2.0))),
)


def _spec(label: str, overrides: Sequence[str], step_s: float, mode: str, strategy: str,
          seed: int) -> RunSpec:
    return RunSpec("robustness", label, SCENARIO, tuple(overrides), strategy, seed, False,
                   step_s, mode)


def case_specs(cases: Sequence[tuple[str, tuple[str, ...]]], seeds: Sequence[int]
               ) -> list[RunSpec]:
    """For each (label, overrides), step and seed: the fixed run, then adaptive in
    each human-caused mode."""
    specs = []
    for label, overrides in cases:
        for step_s in STEPS_S:
            for seed in seeds:
                specs.append(_spec(label, overrides, step_s, "paper", "fixed", seed))
                specs += [_spec(label, overrides, step_s, mode, "adaptive", seed)
                          for mode in HUMAN_CAUSED_MODES]
    return specs


CHECKS = ("recovered", "reduction_ok", "range_ok")


def _judge(adaptive: dict[str, Any], fixed: dict[str, Any]) -> dict[str, Any]:
    relative = relative_metrics(adaptive, fixed)
    recovery_s = adaptive.get("recovery_s")
    return {"recovered": recovery_s is not None
            and recovery_s <= RECOVERY_WITHIN_S + TIME_TOLERANCE_S,
            "recovery_s": recovery_s,
            "force_2_steps_after_mN": adaptive.get("force_2_steps_after_mN"),
            "force_reduction_pct": relative["force_reduction_pct"],
            "angle_range_pct": relative["angle_range_pct"],
            "reduction_ok": relative["force_reduction_pct"] >= ADAPTIVE_MIN_REDUCTION_PCT,
            "range_ok": relative["angle_range_pct"] >= ADAPTIVE_MIN_ANGLE_RANGE_PCT}


def judged(outcomes: Sequence[RunOutcome]) -> list[dict[str, Any]]:
    """One row per case (label, step, seed, mode): the checks against its fixed run."""
    fixed = {(o.spec.config, o.spec.step_s, o.spec.seed): o.metrics
             for o in outcomes if o.spec.strategy == "fixed"}
    return [{"case": o.spec.config, "step_s": o.spec.step_s, "seed": o.spec.seed,
             "mode": o.spec.human_caused_mode,
             **_judge(o.metrics, fixed[(o.spec.config, o.spec.step_s, o.spec.seed)])}
            for o in outcomes if o.spec.strategy != "fixed"]


def rates(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per mode and step: the fraction of cases passing each check (a case passes when
    every seed does), and the cases that do not recover."""
    out = []
    for mode in HUMAN_CAUSED_MODES:
        for step_s in STEPS_S:
            mine = [r for r in rows if r["mode"] == mode and r["step_s"] == step_s]
            cases = sorted({r["case"] for r in mine}, key=[r["case"] for r in mine].index)
            per_case = {case: [r for r in mine if r["case"] == case] for case in cases}

            def share(check: str, per_case: dict[str, list[dict[str, Any]]] = per_case
                      ) -> float:
                return float(np.mean([all(r[check] for r in runs)
                                      for runs in per_case.values()]))

            out.append({"mode": mode, "step_s": step_s, "cases": len(cases),
                        **{check: share(check) for check in CHECKS},
                        "not_recovered": [case for case, runs in per_case.items()
                                          if not all(r["recovered"] for r in runs)]})
    return out


def worse_than_paper(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Cases and checks that the paper's module passes for every seed and rcm-shift
    does not, with both modes' mean recovery time (None: some seed never recovers)."""
    out = []
    for case, step_s in sorted({(r["case"], r["step_s"]) for r in rows}):
        runs = {mode: [r for r in rows if r["case"] == case and r["step_s"] == step_s
                       and r["mode"] == mode] for mode in HUMAN_CAUSED_MODES}
        if not runs["paper"] or not runs["rcm-shift"]:
            continue
        lost = [check for check in CHECKS if all(r[check] for r in runs["paper"])
                and not all(r[check] for r in runs["rcm-shift"])]
        if lost:
            out.append({"case": case, "step_s": step_s, "checks": lost,
                        **{f"{mode}_recovery_s": _mean_recovery_s(runs[mode])
                           for mode in HUMAN_CAUSED_MODES}})
    return out


def _mean_recovery_s(runs: Sequence[dict[str, Any]]) -> float | None:
    times = [r["recovery_s"] for r in runs]
    return None if None in times else float(np.mean(times))


def map_cases(chosen: Map) -> list[tuple[str, tuple[str, ...]]]:
    """One case per pair of the map's values, labelled "label1 | label2"."""
    return [(f"{label1} | {label2}", (f"{chosen.key1}={v1!r}", f"{chosen.key2}={v2!r}"))
            for label1, v1 in chosen.values1 for label2, v2 in chosen.values2]


def map_table(chosen: Map, rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """A map's rows as `heatmap` draws them: one panel a mode ("strategy"), the
    two conditions' labels as keys, `recovered` as 0 or 1."""
    labels = {f"{l1} | {l2}": (l1, l2) for l1, _ in chosen.values1 for l2, _ in chosen.values2}
    return [{"strategy": r["mode"], chosen.name1: labels[r["case"]][0],
             chosen.name2: labels[r["case"]][1], "step_s": r["step_s"],
             "recovered": float(r["recovered"]),
             "force_2_steps_after_mN": r["force_2_steps_after_mN"]}
            for r in rows if r["case"] in labels]


def run_robustness(seeds: Sequence[int], jobs: int, maps: bool = True,
                   progress: ProgressCallback | None = None) -> dict[str, Any]:
    """Every case and map; the rows, the rates per mode and step, the cases where
    rcm-shift does worse than the paper's module."""
    cases = [(f"{v.condition}: {v.value}", v.overrides) for v in variations()]
    map_sets = [(chosen, map_cases(chosen)) for chosen in MAPS] if maps else []
    specs = case_specs(cases, seeds)
    for _, pairs in map_sets:
        specs += case_specs(pairs, seeds[:1])
    outcomes = run_all(specs, jobs, progress, work=execute_with_recovery)
    rows = judged(outcomes)
    one_at_a_time = [r for r in rows if r["case"] in {label for label, _ in cases}]
    return {"scenario": SCENARIO, "seeds": list(seeds), "steps_s": list(STEPS_S),
            "recovery_within_s": RECOVERY_WITHIN_S,
            "rates": rates(one_at_a_time), "worse_than_paper": worse_than_paper(one_at_a_time),
            "cases": one_at_a_time,
            "maps": [{"name": chosen.name, "rows": map_table(chosen, rows)}
                     for chosen, _ in map_sets]}


def render_markdown(results: dict[str, Any]) -> str:
    """The rates per mode and step, the failing cases, and where rcm-shift does worse."""
    lines = [f"# Recovery robustness ({results['scenario']}, seeds "
             f"{', '.join(map(str, results['seeds']))})", "",
             f"A case recovers when |tau| <= beta + c within {results['recovery_within_s']:g} s "
             "of the eye rotation's end, for every seed. Reduction and range are against "
             "the fixed RCM run of the same case.", "",
             "| mode | step | cases | recovered | reduction >= 40 % | range >= 90 % |",
             "|---|---|---|---|---|---|"]
    for rate in results["rates"]:
        lines.append(f"| {rate['mode']} | {rate['step_s']:g} s | {rate['cases']} | "
                     f"{100 * rate['recovered']:.0f} % | {100 * rate['reduction_ok']:.0f} % | "
                     f"{100 * rate['range_ok']:.0f} % |")
    lines.append("")
    for rate in results["rates"]:
        failing = "; ".join(rate["not_recovered"]) or "none"
        lines.append(f"- not recovered, {rate['mode']} at {rate['step_s']:g} s: {failing}")
    worse = results["worse_than_paper"]
    lines += ["", "Where the paper's module passes a check (every seed) and rcm-shift "
              "does not: " + ("; ".join(
                  f"{w['case']} at {w['step_s']:g} s ({', '.join(w['checks'])}; recovery "
                  f"{_seconds(w['rcm-shift_recovery_s'])} against "
                  f"{_seconds(w['paper_recovery_s'])})" for w in worse) or "none"), ""]
    return "\n".join(lines)


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def write_robustness(out: Path, results: dict[str, Any]) -> list[Path]:
    """robustness.json, robustness.md and, per map and step, a heatmap of the recovery
    (paper and rcm-shift side by side); the paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "robustness.json", out / "robustness.md"]
    written[0].write_text(json.dumps(results, indent=1, allow_nan=False), encoding="utf-8")
    written[1].write_text(render_markdown(results), encoding="utf-8")
    for chosen in results["maps"]:
        name1, name2 = chosen["name"].split(" x ")
        for step_s in STEPS_S:
            table = [row for row in chosen["rows"] if row["step_s"] == step_s]
            if not table:
                continue
            path = heatmap(out, table, "recovered", name1, name2)
            final = out / (f"recovery__{name1}__{name2}__{step_s:g}s.png".replace(" ", "_")
                           .replace("/", "_"))
            path.replace(final)
            written.append(final)
    return written
