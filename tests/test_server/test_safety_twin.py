"""The supervisor between controller and plant, on the digital twin: the split loop
keeps the twin's samples bit for bit, the hard force limit stops motion within one
period and freezes learning, clamps act and are flagged, every trip is an event in
the state and the recording, and console sessions with trips and clamps re-simulate
exactly."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cycle import twin_cycle
from controller.master import MasterScript
from controller.requests import EStop, EStopReset, Pause, Reset, RotateEye, SetMaster, SetParams
from controller.safety import with_safety_overrides
from controller.scenario import Scenario, build_scenario, load_scenario
from controller.simulation import Sample, Simulation, run_scenario
from server.robot.network_plant import NetworkPlant
from server.runtime.loop import CommandRejectedError, ControlLoop
from server.runtime.presets import paper_presets
from sessions.live import LiveRecording
from sessions.reader import load_session
from sessions.recording import Recorder, start_recording
from sessions.resim import resimulate

PERIOD_S = 0.01


def live(scenario: Scenario, **safety: Any) -> Scenario:
    """The scenario as the console runs it (server/web/app.py live_scenario: its step the
    loop period, no scripted events, built from the raw TOML that a recording keeps),
    with [safety] values."""
    raw = copy.deepcopy(with_safety_overrides(scenario.raw, safety))
    raw.setdefault("run", {})["step_s"] = PERIOD_S
    raw["events"] = []
    return build_scenario(raw)


def run(loop: ControlLoop, ticks: int) -> list[Sample]:
    return [s for s in (loop.tick() for _ in range(ticks)) if s is not None]


class Events:
    def __init__(self) -> None:
        self.seen: list[tuple[str, int, dict[str, Any]]] = []

    def __call__(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        self.seen.append((kind, step, data))

    def of(self, kind: str) -> list[tuple[str, int, dict[str, Any]]]:
        return [e for e in self.seen if e[0] == kind]


def record(loop: ControlLoop, path: Path) -> Recorder:
    """Start a recording of a running loop the way the console does."""
    def begin() -> Recorder:
        assert loop.sim is not None
        recorder = start_recording(loop.sim, path)
        loop.add_sink(recorder)
        loop.add_event_listener(recorder.event)
        return recorder

    started = loop.submit(begin)
    loop.tick()
    return started.result(timeout=0)


@pytest.mark.parametrize("strategy", ["fixed", "adaptive", "airs"])
def test_the_cycle_on_the_twin_gives_the_simulations_samples_bit_for_bit(strategy):
    scenario = load_scenario("phantom-master-slave")
    expected = run_scenario(scenario, strategy)
    sim = Simulation.from_scenario(scenario, strategy)
    cycle = twin_cycle(sim)
    script = MasterScript(list(scenario.master.segments))
    got = []
    while not script.done(sim.plant_state.t_s):
        got.append(cycle.step(script.command(sim.plant_state.t_s)).sample)
    assert [s.to_dict() for s in got] == [s.to_dict() for s in expected]


def test_held_steps_re_simulate_bit_for_bit_also_from_a_recording_started_held(
        tmp_path: Path) -> None:
    """A held step commands +0.0 (the fixed strategy's zero command gives -0.0), and a
    recording that starts while the emergency stop holds the twin re-runs held: with
    the eye turned, an adaptive twin let go would turn itself (human-caused module)."""
    loop = ControlLoop(Simulation.from_scenario(live(load_scenario("phantom-master-slave"))))
    loop.request(EStop())
    loop.request(RotateEye(np.pi / 18, (1.0, 0.0, 0.0), 0.2))
    run(loop, 40)
    assert loop.latest.tau_norm_mN > 200.0  # above beta + c
    recording = LiveRecording(loop, tmp_path)
    state = recording.start("held")
    run(loop, 20)
    loop.request(EStopReset())
    run(loop, 20)
    recording.stop()
    session = load_session(tmp_path / state["file"])
    assert session.metadata["held"] == {"estop": True, "trips": []}
    assert all(math.copysign(1.0, v) == 1.0 for v in session.samples[0]["qdot_cmd_mm_s"])
    assert session.samples[-1]["module"] == "human-caused"
    result = resimulate(session)
    assert result.identical, result.first_difference


def test_the_hard_force_limit_stops_motion_within_one_period_and_freezes_learning(
        tmp_path: Path) -> None:
    # The phantom eye slips at a force below 1.5 N: let it hold more, so that the
    # default limit can be reached.
    scenario = load_scenario("phantom-master-slave", ["eye.slip_force_mN=4000"])
    loop = ControlLoop(Simulation.from_scenario(live(scenario)), paper_presets(scenario))
    limit = loop.supervisor.limits.force_limit_mN
    assert limit == 1500.0  # the default
    events = Events()
    loop.add_event_listener(events)
    recorder = record(loop, tmp_path / "trip.mcap")
    loop.request(SetMaster(0.05, 0.0, 0.2))
    run(loop, 20)
    loop.request(RotateEye(np.pi / 18, (0.0, 1.0, 0.0), 0.5))  # the surgeon turns the eye
    samples = run(loop, 80)
    over = next(i for i, s in enumerate(samples) if s.tau_norm_mN > limit)
    assert all(s.tau_norm_mN <= limit for s in samples[:over])
    assert any(np.any(s.qdot_cmd_mm_s != 0) for s in samples[over - 3:over])  # moving
    # The step that reads the force above the limit already commands zero.
    tripped = samples[over]
    assert np.all(tripped.qdot_cmd_mm_s == 0.0) and not tripped.learning
    assert all(np.all(s.qdot_cmd_mm_s == 0.0) and not s.learning for s in samples[over:])
    weights = loop.runtime.learning.weights.copy()
    trip = events.of("safety-trip")
    assert [(e[1], e[2]["reason"]) for e in trip] == [(tripped.step, "force-limit")]
    assert trip[0][2]["values"]["force_mN"] > limit
    # In the state, the preset/master is zeroed, motion is refused, the reset too while
    # the force is still above the limit.
    state = loop.state_dict()
    assert state["safety"]["tripped"] == ["force-limit"]
    assert not state["safety"]["motion_enabled"]
    assert loop.status.tripped == ("force-limit",) and loop.status.master.insertion_mm_s == 0
    refused = [loop.request(SetMaster(0.05, 0.0, 0.0)), loop.request(EStopReset())]
    loop.tick()
    for future in refused:
        with pytest.raises(CommandRejectedError):
            future.result(timeout=0)
    np.testing.assert_array_equal(loop.runtime.learning.weights, weights)  # frozen
    # Once the eye is turned back the force falls; the reset is then accepted.
    loop.request(RotateEye(-np.pi / 18, (0.0, 1.0, 0.0), 0.3))
    run(loop, 60)
    assert loop.latest.tau_norm_mN < limit
    reset = loop.request(EStopReset())
    loop.tick()
    assert reset.result(timeout=0)["cleared"] == ["force-limit"]
    assert loop.supervisor.motion_allowed
    loop.request(SetMaster(0.05, 0.0, 0.0))
    moving = run(loop, 5)
    assert any(np.any(s.qdot_cmd_mm_s != 0.0) for s in moving)
    stop = loop.submit(lambda: (loop.remove_sink(recorder),
                                loop.remove_event_listener(recorder.event)))
    loop.tick()
    stop.result(timeout=0)
    recorder.close()

    session = load_session(tmp_path / "trip.mcap")
    recorded = [(e["kind"], e["step"], e["data"].get("reason")) for e in session.events]
    assert ("safety-trip", tripped.step, "force-limit") in recorded
    assert any(kind == "safety-reset" for kind, _, _ in recorded)
    result = resimulate(session)
    assert result.identical, result.first_difference


def test_a_lower_limit_from_the_scenario_trips_at_a_lower_force() -> None:
    scenario = load_scenario("phantom-master-slave", ["controller.strategy=fixed"])
    loop = ControlLoop(Simulation.from_scenario(live(scenario, force_limit_mN=300.0)))
    assert loop.supervisor.limits.force_limit_mN == 300.0
    loop.request(RotateEye(np.pi / 18, (0.0, 1.0, 0.0), 0.5))
    samples = run(loop, 60)
    over = next(i for i, s in enumerate(samples) if s.tau_norm_mN > 300.0)
    assert loop.status.tripped == ("force-limit",)
    assert loop.supervisor.trips["force-limit"].step == samples[over].step


def test_clamps_act_are_flagged_once_and_re_simulate_exactly(tmp_path: Path) -> None:
    # q1 starts near its bound and the speed limit is low, so both clamps act.
    base = load_scenario("phantom-master-slave",
                         ["robot.initial_q_mm=[11.0, 0.0, 11.5, 0.0, 0.0]"])
    scenario = live(base, max_joint_speed_mm_s=1.0)
    loop = ControlLoop(Simulation.from_scenario(scenario), paper_presets(base))
    events = Events()
    loop.add_event_listener(events)
    recorder = record(loop, tmp_path / "clamps.mcap")
    loop.request(SetMaster(-0.2, 0.05, 0.0))  # theta1 < 0 moves q1, q3 outward
    samples = run(loop, 200)
    speeds = np.array([np.abs(s.qdot_cmd_mm_s).max() for s in samples])
    assert speeds.max() == pytest.approx(1.0)  # never faster than the limit
    upper = loop.robot.joint_upper_mm
    assert all(np.all(s.q_mm <= upper + 1e-12) for s in samples)
    assert any(s.at_limit.any() for s in samples)
    counts = loop.state_dict()["safety"]["counters"]["clamped_steps"]
    assert counts["joint-speed"] > 0 and counts["joint-limit"] > 0
    clamp_events = events.of("safety-clamp")
    started = [r for e in clamp_events for r in e[2]["reasons"]]
    assert set(started) == {"joint-speed", "joint-limit"}
    assert len(clamp_events) < 10  # flagged when a clamp starts, not every step
    assert loop.supervisor.motion_allowed  # a clamp is not a trip
    stop = loop.submit(lambda: (loop.remove_sink(recorder),
                                loop.remove_event_listener(recorder.event)))
    loop.tick()
    stop.result(timeout=0)
    recorder.close()
    result = resimulate(tmp_path / "clamps.mcap")
    assert result.identical, result.first_difference


def test_twin_only_requests_are_refused_on_a_robot_and_nothing_moves_unconnected():
    scenario = load_scenario("phantom-master-slave")
    # A robot address nobody answers at: the plant waits for it.
    plant = NetworkPlant.for_scenario("udp://127.0.0.1:9", PERIOD_S, scenario)
    loop = ControlLoop(Simulation.from_scenario(live(scenario)), plant=plant)
    try:
        assert loop.sim is None
        early = loop.request(SetMaster(0.05, 0.0, 0.0))  # before the first cycle, too
        assert run(loop, 5) == []  # no reading: no sample
        requests = [early, loop.request(RotateEye(0.1, (0.0, 1.0, 0.0), 0.5)),
                    loop.request(Reset()),
                    loop.request(Pause()), loop.request(SetMaster(0.05, 0.0, 0.0)),
                    loop.request(EStopReset())]
        loop.tick()
        for future in requests:
            with pytest.raises(CommandRejectedError):
                future.result(timeout=0)
        assert loop.state_dict() is None
        assert "disconnected" in loop.safety_state["tripped"]
        assert not loop.safety_state["plant"]["connected"]
        changed = loop.request(SetParams({"beta_mN": 80.0}))  # the controller's own: allowed
        loop.tick()
        assert changed.result(timeout=0)["params"]["beta_mN"] == 80.0
    finally:
        loop.stop()
