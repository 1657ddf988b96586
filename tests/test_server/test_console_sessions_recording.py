"""`sessions.live.LiveRecording` on the console's control loop, stepped by hand (no
thread): what it records, that it hands the loop's thread nothing but a copy and a tap,
and what it does with a file it cannot write."""

from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest
from support import polling

from controller.requests import RotateEye, SetMaster, SetParams
from controller.scenario import load_scenario
from controller.simulation import Simulation
from controller.step import OperatorCommand
from server.runtime.loop import Attachment, ControlLoop
from server.runtime.presets import paper_presets
from sessions.live import LiveRecording, RecordingStateError, _Tap
from sessions.reader import load_session
from sessions.recording import RecordingError
from sessions.resim import resimulate


def make_loop() -> ControlLoop:
    scenario = load_scenario("phantom-master-slave")
    return ControlLoop(Simulation.from_scenario(scenario), paper_presets(scenario))


def run(loop: ControlLoop, ticks: int) -> list:
    return [loop.tick() for _ in range(ticks)]


def test_a_live_recording_holds_every_step_from_its_start(tmp_path: Path) -> None:
    loop = make_loop()
    loop.request(SetMaster(0.05, 0.0, 0.1))
    run(loop, 30)  # the twin is already moving when the recording starts
    recording = LiveRecording(loop, tmp_path / "sessions")
    state = recording.start("by hand")
    assert state["recording"] and state["label"] == "by hand"
    path = tmp_path / "sessions" / state["file"]
    assert recording.active_paths() == {path}
    samples = run(loop, 20)
    loop.request(RotateEye(0.1, (0.0, 1.0, 0.0), 0.2))
    loop.request(SetParams({"beta_mN": 60.0, "strategy": "airs"}))
    samples += run(loop, 30)
    with pytest.raises(RecordingStateError, match="already recording"):
        recording.start()
    stopped = recording.stop()
    samples_after = run(loop, 5)  # not recorded
    assert not stopped["recording"] and stopped["last"]["samples"] == len(samples)
    assert recording.active_paths() == set()
    assert all(getattr(sink, "name", "") != "recorder" for sink in loop._sinks)

    session = load_session(path)
    assert session.samples == [s.to_dict() for s in samples]
    assert session.samples[-1]["step"] < samples_after[0].step
    operator_events = [e["kind"] for e in session.events
                       if not e["kind"].startswith("safety-")]  # the supervisor's own
    assert operator_events == ["eye-rotation", "strategy", "params"]
    assert session.metadata["initial_state"]["step_index"] == samples[0].step
    assert session.metadata["label"] == "by hand"
    assert resimulate(session).identical  # the snapshot is the state it started from
    with pytest.raises(RecordingStateError, match="no recording"):
        recording.stop()


def test_a_file_that_cannot_be_written_leaves_nothing_behind(tmp_path: Path) -> None:
    loop = make_loop()
    run(loop, 3)
    blocked = tmp_path / "not-a-directory"
    blocked.write_text("a file where the sessions directory should be")
    recording = LiveRecording(loop, blocked)
    with pytest.raises(RecordingError, match="not-a-directory"):
        recording.start()
    assert not recording.recording and recording.state()["file"] is None
    assert not blocked.read_text().startswith("\x89MCAP")
    assert all(getattr(sink, "name", "") != "recorder" for sink in loop._sinks)
    run(loop, 3)  # the loop goes on


def test_a_file_deleted_while_recording_is_reported_not_a_clean_stop(tmp_path: Path) -> None:
    loop = make_loop()
    recording = LiveRecording(loop, tmp_path)
    state = recording.start("doomed")
    run(loop, 20)
    (tmp_path / state["file"]).unlink()  # by hand, from outside the console
    polling.wait_for(lambda: recording.state()["error"], 5, "the recorder to notice")
    assert "deleted" in recording.state()["error"]
    stopped = recording.stop()["last"]
    assert stopped["error"] is not None and "deleted" in stopped["error"]
    assert not (tmp_path / state["file"]).exists()
    run(loop, 3)  # the loop goes on


class _FakeRecorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.dropped = 0

    def sample(self, sample: object, log_time_ns: int | None = None) -> None:
        self.calls.append(("sample", sample, log_time_ns))

    def event(self, kind: str, step: int, t_s: float, data: dict,
              log_time_ns: int | None = None) -> None:
        self.calls.append(("event", kind, log_time_ns))


def test_the_tap_hands_over_what_came_before_the_recorder_in_order() -> None:
    tap = _Tap()
    tap.sample("s0")
    tap.event("master", 1, 0.01, {})
    tap.sample("s1")
    tap.event("no-such-kind", 2, 0.02, {})  # left out, counted
    recorder = _FakeRecorder()
    tap.attach(recorder)  # type: ignore[arg-type]
    tap.sample("s2")
    kinds = [(c[0], c[1]) for c in recorder.calls]
    assert kinds == [("sample", "s0"), ("event", "master"), ("sample", "s1"),
                     ("sample", "s2")]
    held_times = [c[2] for c in recorder.calls[:3]]
    assert all(isinstance(t, int) for t in held_times) and held_times == sorted(held_times)
    assert recorder.calls[3][2] is None  # after attach: the recorder stamps it itself
    assert tap.skipped_events == 1


def test_a_loop_on_a_robot_is_recorded_without_a_twin_snapshot(tmp_path: Path) -> None:
    scenario = load_scenario("phantom-master-slave")
    source = Simulation.from_scenario(scenario)  # stands in for the robot's readings

    class RobotLoop:
        """What LiveRecording uses of a ControlLoop on a robot plant: no twin."""

        plant_kind = "udp"

        def __init__(self) -> None:
            self.scenario = scenario
            self.sinks: list = []
            self.listeners: list = []

        def attach(self, sink: object, listener: object) -> Future:
            self.sinks.append(sink)
            self.listeners.append(listener)
            return done(Attachment(None, scenario.controller, 0))

        def detach(self, sink: object, listener: object) -> Future:
            self.sinks.remove(sink)
            self.listeners.remove(listener)
            return done(None)

    def done(value: object) -> Future:
        future: Future = Future()
        future.set_result(value)
        return future

    loop = RobotLoop()
    recording = LiveRecording(loop, tmp_path)  # type: ignore[arg-type]
    state = recording.start("robot")
    samples = [source.step(OperatorCommand(np.array([0.02, 0.0]), 0.0)) for _ in range(12)]
    for sample in samples:
        for sink in loop.sinks:
            sink.sample(sample)
    recording.stop()
    assert loop.sinks == [] and loop.listeners == []
    session = load_session(tmp_path / state["file"])
    assert session.metadata["plant"] == "udp" and "initial_state" not in session.metadata
    assert session.samples == [s.to_dict() for s in samples]
