"""The control loop, tick by tick (no thread): changes apply between steps at a known
step index, the emergency stop latches, presets play, sinks and listeners fan out; on
its thread: absolute deadlines, and paced by a robot (each STATE answered in the tick
it starts; a silent robot still ticked on the loop's clock; a flood bounded; a robot
of another period does not pace)."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from support.loop import FakeRecorder
from support.robot import PacedRig

from controller.events import EventKind
from controller.requests import (
    EStop,
    EStopReset,
    Pause,
    PlayPreset,
    Reset,
    ResetLearning,
    Resume,
    RotateEye,
    SetMaster,
    SetParams,
)
from controller.safety import SafetyLimits
from controller.sample_buffer import SampleBuffer
from controller.scenario import load_scenario
from controller.simulation import Sample, Simulation
from server.runtime.loop import PACED_MIN_GAP_PERIODS, CommandRejectedError, ControlLoop
from server.runtime.presets import paper_presets

PERIOD_S = 0.01


def make_loop(strategy: str | None = None) -> ControlLoop:
    base = load_scenario("phantom-master-slave")
    live = replace(base, step_s=PERIOD_S, events=())
    return ControlLoop(Simulation.from_scenario(live, strategy), paper_presets(base))


def run(loop: ControlLoop, ticks: int) -> list[Sample]:
    return [s for s in (loop.tick() for _ in range(ticks)) if s is not None]


def test_a_change_takes_effect_at_the_step_its_event_names() -> None:
    loop = make_loop()
    recorder = FakeRecorder()
    loop.add_sink(recorder)
    loop.add_event_listener(recorder.event)
    run(loop, 5)
    future = loop.request(SetParams({"strategy": "fixed", "beta_mN": 42.0}))
    assert not future.done()  # applied by the loop, between steps
    sample = loop.tick()
    result = future.result(timeout=0)
    assert result["step"] == sample.step == 5
    assert sample.strategy == "fixed"
    assert recorder.samples[4].strategy == "adaptive"
    kinds = [(kind, step) for kind, step, _, _ in recorder.events]
    assert kinds == [("strategy", 5), ("params", 5)]
    _, _, t_s, data = recorder.events[1]
    assert t_s == pytest.approx(sample.t_s)
    assert data["changes"] == {"beta_mN": 42.0}
    assert data["params"]["beta_mN"] == 42.0
    assert loop.status.params.beta_mN == 42.0


@pytest.mark.parametrize("changes", [{"beta_mN": -1.0}, {"strategy": "bogus"},
                                     {"no_such": 1.0}, {"l_r": float("nan")}])
def test_an_invalid_change_is_refused_and_changes_nothing(changes: dict[str, Any]) -> None:
    loop = make_loop()
    events: list[str] = []
    loop.add_event_listener(lambda kind, *_: events.append(kind))
    before = loop.sim.params
    future = loop.request(SetParams(changes))
    loop.tick()
    with pytest.raises(ValueError):
        future.result(timeout=0)
    assert loop.sim.params == before
    assert events == []


def test_an_empty_change_changes_nothing_and_sends_no_event() -> None:
    loop = make_loop()
    events: list[str] = []
    loop.add_event_listener(lambda kind, *_: events.append(kind))
    before = loop.sim.params
    future = loop.request(SetParams({}))
    loop.tick()
    assert future.result(timeout=0)["params"] == before.to_dict()
    assert loop.sim.params == before and events == []


def test_master_command_moves_the_twin_and_bad_values_are_refused() -> None:
    loop = make_loop("fixed")
    run(loop, 3)
    loop.request(SetMaster(0.05, 0.0, 0.0, source="test"))
    samples = run(loop, 20)
    assert samples[0].master.theta_rad_s[0] == 0.05
    assert samples[-1].theta_rad[0] > samples[0].theta_rad[0]
    for bad in ((float("inf"), 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, -100.0)):
        future = loop.request(SetMaster(*bad))
        loop.tick()
        with pytest.raises(ValueError):
            future.result(timeout=0)
    assert loop.status.master.theta_rad_s[0] == 0.05


def test_emergency_stop_latches_zero_velocity_and_no_learning() -> None:
    loop = make_loop("adaptive")
    loop.request(SetMaster(0.05, 0.0, 0.2))
    run(loop, 50)
    weights = loop.sim.learning.weights.copy()
    loop.request(EStop(source="test"))
    loop.request(RotateEye(np.pi / 18, (0.0, 1.0, 0.0), 0.2))  # a disturbance is still allowed
    held = run(loop, 80)
    assert all(np.all(s.qdot_cmd_mm_s == 0.0) and not s.learning for s in held)
    assert held[-1].step == held[0].step + 79  # the twin keeps stepping
    assert max(s.tau_norm_mN for s in held) > loop.sim.params.beta_mN + loop.sim.params.c_mN
    assert held[0].strategy == "adaptive"
    np.testing.assert_array_equal(loop.sim.learning.weights, weights)
    assert loop.status.estop and loop.status.master.theta_rad_s[0] == 0.0

    for request in (loop.request(SetMaster(0.05, 0.0, 0.0)), loop.request(PlayPreset("sweep"))):
        loop.tick()
        with pytest.raises(CommandRejectedError):
            request.result(timeout=0)
    loop.request(EStopReset())
    loop.tick()
    assert not loop.status.estop
    # Released, the adaptive strategy reacts to the force again (human-caused module).
    moving = run(loop, 5)
    assert any(np.any(s.qdot_cmd_mm_s != 0.0) for s in moving)


def test_pause_stops_stepping_but_still_applies_changes() -> None:
    loop = make_loop()
    run(loop, 4)
    loop.request(Pause())
    assert loop.tick() is None
    step = loop.sim.step_index
    future = loop.request(SetParams({"c_mN": 55.0}))
    assert loop.tick() is None
    assert future.result(timeout=0)["params"]["c_mN"] == 55.0
    assert loop.sim.step_index == step
    loop.request(Resume())
    assert loop.tick().step == step


def test_reset_and_reset_learning() -> None:
    loop = make_loop("adaptive")
    recorder = FakeRecorder()
    loop.add_event_listener(recorder.event)
    loop.request(SetMaster(0.05, 0.0, 0.0))
    run(loop, 40)
    loop.request(RotateEye(np.pi / 18, (0.0, 1.0, 0.0), 0.1))
    run(loop, 60)
    assert np.any(loop.sim.learning.weights != 0.0)
    loop.request(Pause())
    loop.request(ResetLearning())
    loop.tick()
    assert np.all(loop.sim.learning.weights == 0.0) and np.all(loop.sim.learning.bias == 0.0)
    loop.request(Resume())
    at_reset = loop.sim.step_index
    loop.request(Reset())
    first = loop.tick()
    assert first.step == 0 and first.t_s == 0.0
    assert np.all(first.q_mm == loop.sim.scenario.initial_q_mm)
    assert loop.status.master.theta_rad_s[0] == 0.0
    kind, step, t_s, data = recorder.events[-1]
    assert (kind, step, t_s) == ("reset", 0, 0.0)
    assert data["from_step"] == at_reset
    assert {"reset", "reset-learning", "eye-rotation", "master"} <= \
        {k for k, *_ in recorder.events} <= set(EventKind)


def test_signal_set_preset_plays_the_script_by_twin_time() -> None:
    loop = make_loop("fixed")
    base = load_scenario("phantom-master-slave")
    recorder = FakeRecorder()
    loop.add_event_listener(recorder.event)
    run(loop, 7)
    loop.request(PlayPreset("signal-set"))
    first_segment = base.master.segments[0]
    samples = run(loop, 3)
    assert samples[0].master.theta_rad_s[0] == first_segment.theta1_rad_s
    assert samples[0].master.insertion_mm_s == first_segment.insertion_mm_s
    assert loop.status.preset == "signal-set"
    # The scenario's eye rotation fires at its start time after the preset's start.
    event = base.events[0]
    start_t = samples[0].t_s
    while loop.status.preset is not None:
        loop.tick()
    rotations = [e for e in recorder.events if e[0] == "eye-rotation"]
    assert len(rotations) == 1
    assert rotations[0][2] - start_t == pytest.approx(event.start_s, abs=PERIOD_S)
    assert rotations[0][3]["source"] == "preset:signal-set"
    total_s = sum(s.duration_s for s in base.master.segments)
    assert loop.latest.t_s - start_t == pytest.approx(total_s, abs=2 * PERIOD_S)
    assert loop.status.master.theta_rad_s[0] == 0.0
    assert recorder.events[-1][3]["preset_ended"] == "signal-set"


class InterleavedRecorder:
    """Samples and events in the one order the loop hands them out: ("sample" | kind,
    step)."""

    def __init__(self) -> None:
        self.records: list[tuple[str, int]] = []

    def sample(self, sample: Sample) -> None:
        self.records.append(("sample", sample.step))

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        self.records.append((kind, step))


def assert_in_step_order(records: list[tuple[str, int]]) -> None:
    """Every event comes after the sample of the step before its own and before the
    sample of its step (what sessions/resim.py relies on to re-run a recording)."""
    last_sample = -1
    for kind, step in records:
        if kind == "sample":
            assert step > last_sample, records
            last_sample = step
        else:
            assert step == last_sample + 1, (kind, step, last_sample)


def test_a_preset_that_plays_out_ends_after_its_last_sample() -> None:
    loop = make_loop()
    recorder = InterleavedRecorder()
    loop.add_sink(recorder)
    loop.add_event_listener(recorder.event)
    run(loop, 3)
    loop.request(PlayPreset("signal-set"))
    while loop.tick() is not None and loop.status.preset is not None:
        pass
    run(loop, 2)
    events = [kind for kind, _ in recorder.records if kind != "sample"]
    assert events[-1] == "master" and loop.status.preset is None  # the preset's end
    assert_in_step_order(recorder.records)


def test_a_trip_during_a_preset_ends_it_after_the_held_sample() -> None:
    base = load_scenario("phantom-master-slave")
    live = replace(base, step_s=PERIOD_S, events=())
    loop = ControlLoop(Simulation.from_scenario(live), paper_presets(base),
                       limits=SafetyLimits(force_limit_mN=150.0))
    recorder = InterleavedRecorder()
    loop.add_sink(recorder)
    loop.add_event_listener(recorder.event)
    loop.request(PlayPreset("signal-set"))
    while not loop.status.tripped:
        assert loop.tick() is not None
    run(loop, 2)
    kinds = [kind for kind, _ in recorder.records]
    assert "safety-trip" in kinds and loop.status.preset is None
    assert_in_step_order(recorder.records)


def test_sweep_preset_reverses_and_a_master_command_replaces_it() -> None:
    loop = make_loop("fixed")
    loop.request(PlayPreset("sweep"))
    samples = run(loop, 1500)
    rates = {float(np.sign(s.master.theta_rad_s[0])) for s in samples}
    assert rates == {-1.0, 1.0}
    loop.request(SetMaster(0.0, 0.0, 0.0))
    loop.tick()
    assert loop.status.preset is None
    unknown = loop.request(PlayPreset("nope"))
    loop.tick()
    with pytest.raises(ValueError, match="unknown preset"):
        unknown.result(timeout=0)


def test_sinks_drop_oldest_and_a_failing_sink_stops_nobody() -> None:
    loop = make_loop()
    small = loop.subscribe("small", maxlen=3)

    class Broken:
        name = "broken"

        def sample(self, sample: Sample) -> None:
            raise RuntimeError("boom")

    loop.add_sink(Broken())
    recorder = FakeRecorder()
    loop.add_sink(recorder)
    run(loop, 10)
    assert [s.step for s in small.drain()] == [7, 8, 9]
    assert small.dropped == 7
    assert len(recorder.samples) == 10
    stats = loop.stats()
    assert stats["dropped"]["small"] == 7 and stats["sink_errors"] == 10
    loop.remove_sink(recorder)
    run(loop, 2)
    assert len(recorder.samples) == 10


def test_sample_buffer_rejects_a_useless_size_and_waits() -> None:
    with pytest.raises(ValueError):
        SampleBuffer("x", 0)
    buffer: SampleBuffer[int] = SampleBuffer("x", 2)
    assert not buffer.wait(0.01)
    buffer.sample(1)
    assert buffer.wait(0.01) and len(buffer) == 1


def test_the_thread_keeps_absolute_deadlines_and_stops_cleanly() -> None:
    loop = make_loop()
    loop.start()
    try:
        time.sleep(0.5)
        future = loop.request(SetParams({"beta_mN": 60.0}))
        assert future.result(timeout=2)["params"]["beta_mN"] == 60.0
    finally:
        loop.stop()
    assert not loop.running
    steps = loop.latest.step
    assert steps > 10
    stats = loop.stats()
    assert stats["period_p50_ms"] == pytest.approx(PERIOD_S * 1000, rel=0.5)
    late = loop.request(SetParams({"beta_mN": 70.0}))
    with pytest.raises(CommandRejectedError):
        late.result(timeout=1)


@pytest.mark.parametrize("spin_s", [PERIOD_S / 2, PERIOD_S])
def test_a_spinning_loop_ticks_at_its_period_and_stops_at_once(spin_s: float) -> None:
    base = load_scenario("phantom-master-slave")
    live = replace(base, step_s=PERIOD_S, events=())
    loop = ControlLoop(Simulation.from_scenario(live), paper_presets(base), spin_s=spin_s)
    loop.start()
    time.sleep(0.3)
    started = time.monotonic()
    loop.stop()
    assert time.monotonic() - started < 0.5 and not loop.running
    assert 0.3 / PERIOD_S * 0.5 < loop.timing()["ticks"] < 0.3 / PERIOD_S * 1.5


def test_a_negative_spin_is_refused() -> None:
    base = load_scenario("phantom-master-slave")
    with pytest.raises(ValueError, match="spin"):
        ControlLoop(Simulation.from_scenario(base), spin_s=-0.001)


# Long enough that the test's threads, starved on a loaded machine (by other processes'
# real-time loops), still wake within a small part of it.
PACED_PERIOD_S = 0.5


def test_a_robot_paced_loop_answers_each_state_in_the_tick_it_starts() -> None:
    rig = PacedRig(PACED_PERIOD_S)
    try:
        rig.connect()
        assert rig.plant.paces
        rig.timing.start()
        for _ in range(8):  # off the loop's own clock: 0.6 periods apart
            rig.robot.tick()
            rig.listen(0.6 * PACED_PERIOD_S)
        rig.timing.stop()
        answers = rig.timing.summary(PACED_PERIOD_S)
    finally:
        rig.close()
    # On its own clock the loop would skip one of two states that came within one of
    # its periods, and answer the others 0.2, 0.4, ... of a period after they came.
    assert answers.states == answers.answered == 8, answers
    assert answers.latency_us_p50 < PACED_PERIOD_S / 4 * 1e6, answers


def test_a_silent_robot_is_still_ticked_on_the_loops_clock_and_reported() -> None:
    rig = PacedRig(PACED_PERIOD_S)
    try:
        rig.connect()
        assert rig.plant.paces
        ticks = rig.loop.ticks
        rig.listen(6 * PACED_PERIOD_S)  # the robot hears the console, says nothing
        silent_ticks = rig.loop.ticks - ticks
        still_heard = rig.robot.console_alive(time.monotonic())
        lost = rig.plant.health()
        rig.connect()  # and back
        back = rig.plant.paces
    finally:
        rig.close()
    assert 3 <= silent_ticks <= 8  # 6 on the loop's clock
    assert still_heard  # commands and heartbeats went on
    assert not lost.connected and "no valid data" in lost.detail
    links = [data["connected"] for kind, data in rig.events if kind == EventKind.PLANT_LINK]
    assert links[-2:] == [False, True] and back


def test_a_flooding_robot_gets_at_most_one_tick_per_state_and_per_min_gap() -> None:
    rig = PacedRig(PACED_PERIOD_S)
    try:
        rig.connect()
        ticks, states = rig.loop.ticks, rig.robot.states_sent
        started = time.monotonic()
        while time.monotonic() - started < 4 * PACED_PERIOD_S:  # 20 states a period
            rig.robot.tick()
            rig.listen(PACED_PERIOD_S / 20)
        elapsed_s = time.monotonic() - started
        ticks = rig.loop.ticks - ticks
        states = rig.robot.states_sent - states
    finally:
        rig.close()
    assert ticks <= elapsed_s / (PACED_MIN_GAP_PERIODS * PACED_PERIOD_S) + 2 < states
    assert ticks > elapsed_s / PACED_PERIOD_S + 1  # paced: faster than its own clock


def test_a_robot_of_another_period_does_not_pace_the_loop() -> None:
    rig = PacedRig(PACED_PERIOD_S, robot_period_s=2 * PACED_PERIOD_S)
    try:
        rig.connect()
        paces = rig.plant.paces
        detail = rig.plant.health().detail
    finally:
        rig.close()
    assert not paces and "the robot steps every 1000 ms, the loop every 500 ms" in detail
