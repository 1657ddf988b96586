"""Shared helpers for the sessions tests (no tests here): small sessions made on the fly."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.cycle import twin_cycle
from controller.scenario import Scenario, load_scenario
from controller.simulation import Sample, Simulation, run_scenario
from controller.step import OperatorCommand
from sessions.recording import Recorder, record_run, session_metadata


def scripted_session(path: Path, strategy: str = "adaptive") -> tuple[Scenario, list[Sample]]:
    """`rcm-console run --record` of the phantom master-slave scenario."""
    scenario = load_scenario("phantom-master-slave")
    samples = run_scenario(scenario, strategy)
    record_run(path, scenario, strategy, scenario.seed, samples)
    return scenario, samples


def hand_driven_session(path: Path, steps: int = 60) -> tuple[list[Sample], list[dict]]:
    """A live-style recording: a Recorder fed by a hand-written loop that changes a
    parameter, turns the eye, switches strategy, latches and releases the emergency
    stop. Returns the samples and the events as handed to the recorder."""
    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    recorder = Recorder(path, session_metadata(scenario, sim.params, sim.seed))
    samples: list[Sample] = []
    events: list[dict] = []

    def event(kind: str, data: dict) -> None:
        events.append({"kind": kind, "step": sim.step_index, "t_s": sim.plant_state.t_s,
                       "data": data})
        recorder.event(kind, sim.step_index, sim.plant_state.t_s, data)

    stopped = False
    held = twin_cycle(sim, trips=False)  # holds the twin as the console's loop does
    held.supervisor.latch_estop()
    for k in range(steps):
        if k == 10:
            new = sim.set_params(beta_mN=60.0)
            event("params", {"changes": {"beta_mN": 60.0}, "params": new.to_dict()})
        if k == 15:
            rotation = sim.rotate_eye(0.12, (1.0, 0.0, 0.0), 0.4)
            event("eye-rotation", {"angle_rad": rotation.angle_rad,
                                   "axis": list(rotation.axis),
                                   "duration_s": rotation.duration_s})
        if k == 35:
            sim.set_params(strategy="airs")
            event("strategy", {"strategy": "airs"})
        if k == 40:
            stopped = True
            event("estop", {})
        if k == 44:
            stopped = False
            event("estop-reset", {})
        command = OperatorCommand(np.array([0.04 if k < 30 else -0.03, 0.01]),
                                  0.1 if k % 20 < 10 else -0.1)
        sample = held.step(OperatorCommand.zero()).sample if stopped else sim.step(command)
        recorder.sample(sample)
        samples.append(sample)
    recorder.close()
    return samples, events
