"""Re-simulation: unchanged parameters reproduce every sample; other ones do not."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from support.sessions import hand_driven_session, scripted_session

from controller.requests import (
    EStop,
    EStopReset,
    Reset,
    ResetLearning,
    RotateEye,
    SetMaster,
    SetParams,
)
from controller.scenario import load_scenario
from controller.simulation import Simulation
from controller.step import OperatorCommand
from sessions.reader import load_session
from sessions.recording import Recorder, session_metadata, start_recording
from sessions.resim import ResimError, first_difference, metrics, record_rerun, resimulate
from sessions.snapshot import capture_state, restore_state


def _rcm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True,
                          text=True)


@pytest.mark.parametrize("strategy", ["adaptive", "fixed", "airs"])
def test_resim_of_a_headless_run_reproduces_every_sample(tmp_path, strategy):
    path = tmp_path / "run.mcap"
    _, samples = scripted_session(path, strategy)
    result = resimulate(path)
    assert result.identical, result.first_difference
    assert [result.rerun[i].to_dict() for i in result.rerun_for_original] == \
        [s.to_dict() for s in samples]
    assert result.filled_steps == 0


def test_resim_of_a_hand_driven_session_with_events_reproduces_every_sample(tmp_path):
    path = tmp_path / "live.mcap"
    samples, _ = hand_driven_session(path)
    result = resimulate(path)
    assert result.identical, result.first_difference
    assert len(result.rerun) == len(samples)
    kinds = [e["kind"] for e in result.events_applied]
    assert kinds == ["params", "eye-rotation", "strategy", "estop", "estop-reset"]


def test_samples_are_compared_bit_for_bit():
    assert first_difference({"q": [1.0, 0.0]}, {"q": [1.0, -0.0]}) == "q"
    assert first_difference({"q": [float("nan")]}, {"q": [float("nan")]}) is None
    assert first_difference({"learning": True}, {"learning": 1}) == "learning"
    assert first_difference({"t_s": 0.1}, {"t_s": 0.30000000000000004 - 0.2}) == "t_s"


def test_snapshot_round_trip_continues_bit_for_bit():
    scenario = load_scenario("phantom-master-slave")
    command = OperatorCommand(np.array([0.05, 0.01]), 0.1)
    first = Simulation.from_scenario(scenario)
    for _ in range(45):
        first.step(command)
    state = json.loads(json.dumps(capture_state(first)))
    second = Simulation.from_scenario(scenario)
    restore_state(second, state)
    for _ in range(20):
        assert first.step(command).to_dict() == second.step(command).to_dict()
    with pytest.raises(ValueError, match="snapshot"):
        restore_state(second, {"version": 1})


def test_an_rcm_shift_snapshot_carries_the_moving_rcm_point_and_the_module_s_state():
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"', "events.0.axis=[0.0, 1.0, 0.0]"])
    command = OperatorCommand(np.zeros(2))
    first = Simulation.from_scenario(scenario)
    while not first.shift.active:
        first.step(command)
    state = json.loads(json.dumps(capture_state(first)))
    second = Simulation.from_scenario(scenario)
    restore_state(second, state)
    assert second.shift == first.shift
    for _ in range(20):
        assert first.step(command).to_dict() == second.step(command).to_dict()
    # A version 1 snapshot (before rcm-shift) still restores, without them.
    old = {k: v for k, v in state.items() if k not in ("rcm_point_mm", "shift")}
    third = Simulation.from_scenario(scenario)
    restore_state(third, {**old, "version": 1})
    assert third.step_index == state["step_index"] and not third.shift.active


def test_mid_run_recording_reproduces_exactly(tmp_path):
    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    command = OperatorCommand(np.array([0.05, 0.0]), 0.1)
    for _ in range(30):
        sim.step(command)
    recorder = start_recording(sim, tmp_path / "mid.mcap")
    rotation = sim.rotate_eye(0.1, (0.0, 1.0, 0.0), 0.3)
    recorder.event("eye-rotation", sim.step_index, sim.plant_state.t_s,
                   {"angle_rad": rotation.angle_rad, "axis": list(rotation.axis),
                    "duration_s": rotation.duration_s})
    for _ in range(25):
        recorder.sample(sim.step(command))
    recorder.close()
    result = resimulate(tmp_path / "mid.mcap")
    assert result.identical, result.first_difference
    assert result.rerun[0].step == 30


def test_lower_beta_changes_the_rerun_and_overrides_hold(tmp_path):
    path = tmp_path / "live.mcap"
    hand_driven_session(path)
    result = resimulate(path, overrides=["beta_mN=0"])
    assert not result.identical
    assert result.params.beta_mN == 0.0
    # The recorded change of beta (to 60 at step 10) is skipped: beta stays 0.
    assert any(e["kind"] == "params" for e in result.events_skipped)
    out = metrics(result)
    assert out["original"]["steps"] == out["rerun"]["steps"]
    assert out["rerun"]["learning_steps"] >= out["original"]["learning_steps"]
    fixed = resimulate(path, strategy="fixed")
    assert {s.strategy for s in fixed.rerun} == {"fixed"}
    assert metrics(fixed)["rerun"]["learning_steps"] == 0


def test_dropped_samples_are_filled_from_master_events(tmp_path):
    """A recording missing samples still re-runs every step, driven by the last known
    master command, and the samples it has still match."""
    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    recorder = Recorder(tmp_path / "gaps.mcap", session_metadata(scenario, sim.params, sim.seed))
    command = OperatorCommand(np.array([0.03, 0.0]), 0.0)
    recorder.event("master", 0, 0.0, {"theta1_rad_s": 0.03, "theta2_rad_s": 0.0,
                                      "insertion_mm_s": 0.0})
    for k in range(30):
        sample = sim.step(command)
        if not 10 <= k < 15:  # as if the recorder had dropped these
            recorder.sample(sample)
    recorder.close()
    result = resimulate(tmp_path / "gaps.mcap")
    assert result.filled_steps == 5
    assert result.identical
    assert any("dropped" in note for note in result.notes)


def test_bad_overrides_are_refused(tmp_path):
    path = tmp_path / "run.mcap"
    scripted_session(path)
    with pytest.raises(ResimError, match="key=value"):
        resimulate(path, overrides=["beta_mN"])
    with pytest.raises(ResimError, match="beta_mN"):
        resimulate(path, overrides=["beta_mN=-5"])
    with pytest.raises(ResimError, match="no_such_key"):
        resimulate(path, overrides=["eye.no_such_key=1"])
    with pytest.raises(ResimError, match="strategy"):
        resimulate(path, strategy="telepathy")
    # Positive, but its square is 0 or beyond a float: every step of the re-run raised
    # (a 500 from the API).
    for radius in ("1e-320", "1e200"):
        with pytest.raises(ResimError, match="radius_mm"):
            resimulate(path, overrides=[f"eye.radius_mm={radius}"])


@pytest.mark.slow  # a subprocess of the command line: its imports take seconds
def test_resim_command_line(tmp_path):
    path = tmp_path / "run.mcap"
    scripted_session(path)
    same = _rcm("resim", str(path), "--json")
    assert same.returncode == 0, same.stderr
    out = json.loads(same.stdout)
    assert out["identical"] is True and out["changes"] == {}
    assert out["original"] == out["rerun"]
    for key in ("steps", "mean_force_mN", "peak_force_mN", "theta1_range_rad"):
        assert key in out["original"]

    rerun_path = tmp_path / "rerun.mcap"
    other = _rcm("resim", str(path), "--set", "beta_mN=20", "--strategy", "adaptive",
                 "--record", str(rerun_path), "--json")
    assert other.returncode == 0, other.stderr
    out = json.loads(other.stdout)
    assert out["changes"] == {"beta_mN": 20.0, "strategy": "adaptive"}
    assert out["recording"] == str(rerun_path)
    rerun = load_session(rerun_path)
    assert rerun.metadata["source"] == "resim" and rerun.metadata["params"]["beta_mN"] == 20.0
    again = resimulate(rerun_path)  # a recorded re-run is itself reproducible
    assert again.identical, again.first_difference

    text = _rcm("resim", str(path))
    assert text.returncode == 0 and "reproduces every recorded sample exactly" in text.stdout

    bad = _rcm("resim", str(path), "--set", "no_such_key=1")
    assert bad.returncode == 2 and "no_such_key" in bad.stderr
    unsafe = _rcm("resim", str(path), "--set", "safety.force_limit_mN=-1")
    assert unsafe.returncode == 2 and unsafe.stdout == ""
    assert unsafe.stderr.count("\n") == 1 and "safety.force_limit_mN" in unsafe.stderr
    missing = _rcm("resim", str(tmp_path / "absent.mcap"))
    assert missing.returncode == 2 and "no such file" in missing.stderr


def test_record_rerun_keeps_the_timeline(tmp_path):
    path = tmp_path / "live.mcap"
    hand_driven_session(path)
    session = load_session(path)
    result = resimulate(session, overrides=["l_r=2"])
    record_rerun(result, tmp_path / "rerun.mcap", session)
    rerun = load_session(tmp_path / "rerun.mcap")
    assert rerun.sample_times_s == session.sample_times_s
    assert [e["kind"] for e in rerun.events] == [e["kind"] for e in session.events]


def test_console_loop_recording_reproduces_exactly(tmp_path):
    """A recording of the console's control loop (server.runtime.loop), driven through its
    requests, re-simulates sample for sample (the one test here that runs the server's
    loop: imported here, so that the rest of this module needs sessions only)."""
    from server.runtime.loop import ControlLoop
    from server.runtime.presets import paper_presets

    scenario = load_scenario("phantom-master-slave")
    loop = ControlLoop(Simulation.from_scenario(scenario), paper_presets(scenario))

    def ticks(n: int) -> None:
        for _ in range(n):
            loop.tick()

    loop.request(SetMaster(0.05, 0.0, 0.1))
    ticks(12)  # the recording starts mid-run, after some learning

    def begin() -> Recorder:
        recorder = start_recording(loop.sim, tmp_path / "console.mcap")
        loop.add_sink(recorder)
        loop.add_event_listener(recorder.event)
        return recorder

    started = loop.submit(begin)
    ticks(1)
    recorder = started.result()
    ticks(8)
    loop.request(SetParams({"beta_mN": 40.0, "strategy": "airs"}))
    ticks(5)
    loop.request(RotateEye(0.1, (1.0, 0.0, 0.0), 0.5))
    ticks(8)
    loop.request(EStop())
    ticks(4)
    loop.request(EStopReset())
    loop.request(SetMaster(-0.03, 0.01, 0.0))
    ticks(5)
    loop.request(ResetLearning())
    loop.request(SetParams({"strategy": "adaptive"}))
    ticks(5)
    loop.request(Reset())
    ticks(5)
    stopped = loop.submit(lambda: (loop.remove_sink(recorder),
                                   loop.remove_event_listener(recorder.event)))
    ticks(1)
    stopped.result()
    recorder.close()

    result = resimulate(tmp_path / "console.mcap")
    assert result.identical, result.first_difference
    kinds = {e["kind"] for e in result.events_applied}
    assert {"params", "strategy", "eye-rotation", "estop", "estop-reset", "reset",
            "reset-learning", "master"} <= kinds
    assert len(result.rerun) == len(load_session(tmp_path / "console.mcap").samples)
