"""One time base: a scenario's master script, sweep cap and events are in seconds of twin
time, so one scenario is the same experiment at any `run.step_s`; old step counts are
read at the file's own step; an event after the run's end is an error, and a recovery
metric about it None with a note, never a silent 0."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from controller.master import MasterScript, Segment
from controller.metrics import recovery_metrics, summary_metrics
from controller.scenario import ScenarioError, build_scenario, in_seconds, load_scenario
from controller.simulation import run_scenario

STEPS_S = (0.1, 0.02, 0.01)


@pytest.mark.parametrize("step_s", STEPS_S)
def test_one_scenario_lasts_as_long_and_turns_the_eye_when_it_says_at_any_step(
        step_s: float) -> None:
    scenario = load_scenario("phantom-master-slave", [f"run.step_s={step_s}"])
    samples = run_scenario(scenario)
    assert len(samples) == round(8.0 / step_s)
    event = scenario.events[0]

    def eye_angle_rad(t_s: float) -> float:
        """The eye's turn at the last sample before t_s."""
        rotation = [s.eye_rotation for s in samples if s.t_s < t_s - 1e-9][-1]
        return float(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))

    # The eye turns between the event's start and its end, at every step (by most of
    # the event's angle: the twin's eye is held compliantly and gives a little way).
    assert eye_angle_rad(event.start_s) < 0.01
    assert eye_angle_rad(event.start_s + event.duration_s + 0.1) > 0.85 * event.angle_rad
    metrics = summary_metrics(scenario, "adaptive", 0, samples)
    assert metrics["peak_force_after_mN"] is not None
    assert metrics["force_at_rotation_end_mN"] is not None
    assert "recovery_note" not in metrics


@pytest.mark.parametrize("step_s", STEPS_S)
def test_the_script_commands_by_twin_time(step_s: float) -> None:
    scenario = load_scenario("phantom-master-slave", [f"run.step_s={step_s}"])
    script = MasterScript(list(scenario.master.segments))
    ends = np.cumsum([s.duration_s for s in scenario.master.segments])
    for k in range(round(script.duration_s / step_s)):
        t_s = k * step_s
        index = int(np.searchsorted(ends, t_s + 1e-9, side="right"))
        segment = scenario.master.segments[index]
        assert script.command(t_s).insertion_mm_s == segment.insertion_mm_s, (k, t_s)
    assert script.done(round(script.duration_s / step_s) * step_s)
    assert not script.done(script.duration_s - step_s)


def test_old_step_counts_are_seconds_at_the_files_own_step() -> None:
    new = load_scenario("phantom-master-slave")
    old_raw = copy.deepcopy(new.raw)
    steps = (20, 21, 5, 15, 19)
    for segment, n in zip(old_raw["master"]["segments"], steps, strict=True):
        del segment["duration_s"]
        segment["steps"] = n
    old = build_scenario(old_raw)
    assert [s.duration_s for s in old.master.segments] == pytest.approx(
        [s.duration_s for s in new.master.segments])
    assert "steps" not in in_seconds(old_raw)["master"]["segments"][0]
    sweep_raw = copy.deepcopy(load_scenario("phantom-sweep").raw)
    del sweep_raw["master"]["max_duration_s"]
    sweep_raw["master"]["max_steps"] = 300
    assert build_scenario(sweep_raw).master.max_duration_s == pytest.approx(30.0)
    both = copy.deepcopy(old_raw)
    both["master"]["segments"][0]["duration_s"] = 1.0
    with pytest.raises(ScenarioError, match="both steps and duration_s"):
        build_scenario(both)


def test_an_event_after_the_run_is_an_error() -> None:
    raw = {**load_scenario("phantom-master-slave").raw,
           "events": [{"kind": "eye-rotation", "start_s": 9.0, "duration_s": 0.5,
                       "angle_rad": 0.1}]}
    with pytest.raises(ScenarioError, match=r"events\[0\] starts at 9 s, when the run has "
                                            r"ended .* ends at 8 s"):
        build_scenario(raw)


@pytest.mark.parametrize("duration", [-1.0, float("nan"), "2"])
def test_a_segment_lasts_a_finite_number_of_seconds(duration: object) -> None:
    raw = copy.deepcopy(load_scenario("phantom-master-slave").raw)
    raw["master"]["segments"][0]["duration_s"] = duration
    with pytest.raises(ScenarioError, match=r"segments\[0\].duration_s"):
        build_scenario(raw)
    with pytest.raises(ValueError, match="duration_s must be >= 0"):
        MasterScript([Segment(-1.0)])


def test_recovery_metrics_of_a_run_that_ends_before_the_event_are_none() -> None:
    force = np.array([300.0, 250.0, 150.0, 120.0])
    t = np.array([0.0, 0.1, 0.2, 0.3])
    after = recovery_metrics(force, t, 0.1, 200.0)
    assert after["force_at_rotation_end_mN"] == 250.0
    assert after["force_1_step_after_mN"] == 150.0
    assert after["force_2_steps_after_mN"] == 120.0
    assert after["recovery_steps"] == 1 and after["recovery_s"] == pytest.approx(0.1)
    assert after["peak_force_after_mN"] == 150.0 and "recovery_note" not in after
    never = recovery_metrics(force, t, 5.0, 200.0)
    assert never["peak_force_after_mN"] is None and never["recovery_steps"] is None
    assert "before the eye rotation's end" in never["recovery_note"]
    stays = recovery_metrics(np.full(4, 900.0), t, 0.1, 200.0)
    assert stays["recovery_steps"] is None and "stays above 200" in stays["recovery_note"]
