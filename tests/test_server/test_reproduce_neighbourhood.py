"""server.reproduce.neighbourhood: the points, the overrides that make them, the shares,
and at the calibration the same claims as `reproduce`."""

from __future__ import annotations

import pytest

from controller.scenario import load_scenario
from server.reproduce.experiments import reproduce, run_all
from server.reproduce.neighbourhood import (
    CALIBRATED,
    FACTORS,
    SCENARIOS,
    STEPS_S,
    Point,
    fractions,
    point_claims,
    point_specs,
    points,
    variant,
)


def test_points_are_the_calibration_and_each_constant_at_each_factor() -> None:
    chosen = points()
    per_step_and_mode = 1 + len(CALIBRATED) * len(FACTORS)
    assert len(chosen) == per_step_and_mode * len(STEPS_S) * 2
    assert len(set(chosen)) == len(chosen)
    assert sum(p.key is None for p in chosen) == len(STEPS_S) * 2


def test_a_point_scales_each_scenario_s_own_value() -> None:
    point = Point("eye.slip_force_mN", 0.8, 0.01, "rcm-shift")
    for name, overrides in variant(point).items():
        base = load_scenario(name)
        changed = load_scenario(name, list(overrides))
        assert changed.plant.eye.slip_force_mN == pytest.approx(
            0.8 * base.plant.eye.slip_force_mN)
        assert changed.step_s == 0.01
        assert changed.controller.human_caused_mode == "rcm-shift"
    assert set(variant(point)) == set(SCENARIOS)


def test_fractions_count_per_mode_and_step() -> None:
    rows = [{"mode": "paper", "step_s": 0.1, "claims": {"a": True, "b": False}},
            {"mode": "paper", "step_s": 0.01, "claims": {"a": False, "b": False}},
            {"mode": "rcm-shift", "step_s": 0.1, "claims": {"a": True, "b": True}},
            {"mode": "rcm-shift", "step_s": 0.01, "claims": {"a": True, "b": False}}]
    shares = fractions(rows)
    assert shares["paper"]["a"] == {"all": 0.5, "0.1": 1.0, "0.01": 0.0}
    assert shares["rcm-shift"]["b"] == {"all": 0.5, "0.1": 1.0, "0.01": 0.0}


@pytest.mark.slow
def test_at_the_calibration_the_claims_are_reproduce_s() -> None:
    """One repeat of the claimed experiments at the calibrated point (0.1 s, the paper's
    mode) gives the claims `reproduce --repeats 1` gives."""
    point = Point(None, 1.0, 0.1, "paper")
    outcomes = run_all(point_specs(point, 1), jobs=2)
    expected = {c["id"]: c["holds"] for c in reproduce(1, 2)["claims"]}
    assert point_claims(point, outcomes) == expected
