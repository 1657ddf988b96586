"""The paper's claims around the calibration: each calibrated constant at x0.8 and
x1.25 of every scenario's value, one at a time, at the paper's step and the console's,
in the paper's human-caused module and in rcm-shift; in what fraction of these points
each claim holds. `rcm-console reproduce --neighbourhood N` runs it (N repeats a point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from controller.params import HUMAN_CAUSED_MODES
from server.reproduce.claims import evaluate_claims
from server.reproduce.experiments import (
    FIG4_SCENARIO,
    FIG6_SCENARIO,
    TABLE1_SCENARIO,
    ProgressCallback,
    RunOutcome,
    RunSpec,
    aggregate_fig4_5,
    aggregate_fig6,
    aggregate_table1,
    build_grid,
    cached_scenario,
    run_all,
)

# The constants docs/assumptions.md calibrates (per tissue where the scenarios differ).
CALIBRATED = ("controller.thetadot_max_rad_s", "controller.lr_unit_mm_per_mN_rad2",
              "eye.slip_force_mN", "eye.rotational_stiffness_mNmm_per_rad",
              "eye.rotational_damping_mNmms_per_rad", "eye.contact_stiffness_mN_per_mm")
FACTORS = (0.8, 1.25)
STEPS_S = (0.1, 0.01)
SCENARIOS = (FIG4_SCENARIO, FIG6_SCENARIO, TABLE1_SCENARIO)
# The experiments the claims read (Fig. 4 at both steps is reported, not claimed).
CLAIMED_EXPERIMENTS = ("fig4", "fig6", "table1")


@dataclass(frozen=True)
class Point:
    """One point of the neighbourhood: a constant (None: as calibrated) times a factor,
    at a step, in a human-caused mode."""

    key: str | None
    factor: float
    step_s: float
    mode: str

    @property
    def label(self) -> str:
        change = "calibration" if self.key is None else f"{self.key} x{self.factor:g}"
        return f"{change}, {self.step_s:g} s, {self.mode}"


def points() -> list[Point]:
    """The calibration and each constant at each factor, at each step and mode."""
    changes = [(None, 1.0)] + [(key, factor) for key in CALIBRATED for factor in FACTORS]
    return [Point(key, factor, step_s, mode) for mode in HUMAN_CAUSED_MODES
            for step_s in STEPS_S for key, factor in changes]


def _value(scenario: str, key: str) -> float:
    section, leaf = key.split(".")
    return float(cached_scenario(scenario, ()).raw[section][leaf])


def variant(point: Point) -> dict[str, tuple[str, ...]]:
    """Per scenario, the overrides that make `point` (the constant scaled from that
    scenario's own value)."""
    common = (f"run.step_s={point.step_s!r}", f'controller.human_caused_mode="{point.mode}"')
    return {name: common if point.key is None else
            (f"{point.key}={_value(name, point.key) * point.factor!r}", *common)
            for name in SCENARIOS}


def point_specs(point: Point, repeats: int) -> list[RunSpec]:
    """The claimed experiments' runs at `point`: build_grid's, its overrides first."""
    overrides = variant(point)
    return [replace(spec, overrides=(*overrides[spec.scenario], *spec.overrides))
            for spec in build_grid(repeats) if spec.experiment in CLAIMED_EXPERIMENTS]


def point_claims(point: Point, outcomes: Sequence[RunOutcome]) -> dict[str, bool]:
    """Which claims hold at `point`, from its runs (evaluate_claims on its results)."""
    fig4, _ = aggregate_fig4_5(outcomes, variant(point)[FIG4_SCENARIO])
    fig6, fig6_fixed = aggregate_fig6(outcomes)
    table1, table1_fixed, fig7 = aggregate_table1(outcomes)
    results = {"fig4": fig4, "fig6": fig6, "fig6_fixed": fig6_fixed, "table1": table1,
               "table1_fixed": table1_fixed, "fig7": fig7}
    return {claim["id"]: claim["holds"] for claim in evaluate_claims(results)}


def fractions(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per mode and claim: the fraction of points where it holds, over both steps
    ("all") and at each step."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for mode in HUMAN_CAUSED_MODES:
        mine = [r for r in rows if r["mode"] == mode]
        claim_ids = list(mine[0]["claims"]) if mine else []
        out[mode] = {}
        for claim_id in claim_ids:
            shares = {"all": [r["claims"][claim_id] for r in mine]}
            for step_s in STEPS_S:
                shares[f"{step_s:g}"] = [r["claims"][claim_id] for r in mine
                                         if r["step_s"] == step_s]
            out[mode][claim_id] = {name: sum(v) / len(v) for name, v in shares.items() if v}
    return out


def run_neighbourhood(repeats: int, jobs: int, progress: ProgressCallback | None = None
                      ) -> dict[str, Any]:
    """Every point's runs on one pool, then each point's claims and the fractions."""
    chosen = points()
    specs_per_point = [point_specs(point, repeats) for point in chosen]
    outcomes = run_all([spec for specs in specs_per_point for spec in specs], jobs, progress)
    rows, start = [], 0
    for point, specs in zip(chosen, specs_per_point, strict=True):
        mine = outcomes[start:start + len(specs)]
        start += len(specs)
        rows.append({"label": point.label, "key": point.key, "factor": point.factor,
                     "step_s": point.step_s, "mode": point.mode,
                     "claims": point_claims(point, mine)})
    return {"constants": list(CALIBRATED), "factors": list(FACTORS),
            "steps_s": list(STEPS_S), "repeats": repeats, "points": rows,
            "fractions": fractions(rows)}
