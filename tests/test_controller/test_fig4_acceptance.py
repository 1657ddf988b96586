"""Issue acceptance on the twin: in phantom-master-slave with its defaults, the adaptive
strategy halves the mean force of the fixed RCM, has a lower peak after the eye rotation
and keeps the commanded angle range."""

import pytest

from controller.metrics import run_metrics
from controller.scenario import load_scenario
from controller.simulation import run_scenario


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    scenario = load_scenario("phantom-master-slave")
    rotation = scenario.events[0]
    after_s = rotation.start_s + rotation.duration_s
    return {s: run_metrics(run_scenario(scenario, s), after_s) for s in ("fixed", "adaptive")}


def test_adaptive_halves_the_mean_force(runs) -> None:
    assert runs["adaptive"]["mean_force_mN"] <= 0.5 * runs["fixed"]["mean_force_mN"]


def test_adaptive_has_a_lower_peak_after_the_eye_rotation(runs) -> None:
    assert runs["adaptive"]["peak_force_after_mN"] < runs["fixed"]["peak_force_after_mN"]


def test_adaptive_keeps_the_angle_range(runs) -> None:
    # theta2 is never commanded in this scenario (its fixed range is zero).
    assert runs["fixed"]["theta2_range_rad"] == 0.0
    assert runs["adaptive"]["theta1_range_rad"] >= 0.9 * runs["fixed"]["theta1_range_rad"]


def test_both_modules_act(runs) -> None:
    assert runs["adaptive"]["robot_caused_steps"] > 0
    assert runs["adaptive"]["human_caused_steps"] > 0
    assert runs["fixed"]["learning_steps"] == 0
