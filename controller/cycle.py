"""One control cycle: read the plant, run the controller, let the supervisor decide,
command the plant, and describe the step as a `Sample`.

`ControlCycle` is plant + controller runtime + supervisor, stepped one cycle at a time
(`step`, a `CycleResult`); `twin_cycle` is the console's cycle on a twin. A held step
(emergency stop or a trip) runs no controller: it commands zero and learns nothing.
The console's loop (server.runtime.loop) and the re-simulation (sessions.resim) both
run it. Why and how: docs/modules.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.plant import Plant, TwinPlant
from controller.runtime import ControllerRuntime, SimulationRuntime, held_output
from controller.safety import Limited, SafetyLimits, Supervisor, Trip
from controller.simulation import Sample, Simulation, assemble_sample, blocked_step_output
from controller.step import OperatorCommand


@dataclass(frozen=True)
class CycleResult:
    """One cycle's outcome. sample: None when the plant has never given a reading.
    trips: latched this cycle. clamps_started: clamp reasons that acted this cycle and
    not the one before, with the supervisor's detail line."""

    sample: Sample | None
    trips: tuple[Trip, ...] = ()
    clamps_started: tuple[str, ...] = ()
    clamp_detail: str = ""


class ControlCycle:
    """plant + controller runtime + supervisor, stepped one cycle at a time."""

    def __init__(self, plant: Plant, runtime: ControllerRuntime,
                 supervisor: Supervisor) -> None:
        self.plant = plant
        self.runtime = runtime
        self.supervisor = supervisor

    def step(self, command: OperatorCommand) -> CycleResult:
        plant, supervisor = self.plant, self.supervisor
        step, t_s = plant.step_index, plant.t_s
        reading = plant.read()
        trips = supervisor.check(reading, plant.health(), step, t_s)
        plant.set_stop(supervisor.estop)
        if reading is None:  # nothing to control from: hold, and say so
            supervisor.no_clamp()
            plant.set_enabled(False)
            plant.command(np.zeros(5))
            return CycleResult(None, tuple(trips))

        previous_clamps = supervisor.clamping
        limited: Limited | None = None
        runtime = self.runtime
        rcm_point_mm = runtime.rcm_point_mm  # where this step starts from
        pose = runtime.robot.pose(reading.q_mm)  # once, for the controller and sample
        if supervisor.motion_allowed and not supervisor.stale_hold(reading):
            output = runtime.step(reading.q_mm, reading.tau_abc_mN, command, plant.period_s,
                                  pose=pose)
            verdict = supervisor.limit(output.qdot_mm_s, reading.q_mm, plant.period_s,
                                       step, t_s)
            if isinstance(verdict, Trip):
                trips.append(verdict)
            else:
                limited = verdict
        if limited is None:
            if "stale-hold" not in supervisor.clamping:
                supervisor.no_clamp()
            # A held step: rcm-shift starts again only above beta + c.
            runtime.shift = runtime.shift.released()
            output = held_output(runtime, reading.q_mm, reading.tau_abc_mN)
            qdot, stopped, given = np.zeros(5), np.zeros(5, dtype=bool), \
                OperatorCommand.zero()
        else:
            qdot, stopped, given = limited.qdot_mm_s, limited.at_limit, command

        plant.set_enabled(limited is not None)
        at_limit = np.asarray(plant.command(qdot), dtype=bool) | stopped
        if limited is not None:  # the command went out: keep what the step learned
            output = blocked_step_output(output, runtime.learning, runtime.shift,
                                         runtime.params, bool(at_limit.any()))
            runtime.commit(output, plant.period_s,
                           _done_fraction(output.qdot_mm_s, limited.qdot_mm_s))
        sample = assemble_sample(step, t_s, reading.q_mm, reading.tau_abc_mN, output, qdot,
                                 runtime.robot, rcm_point_mm, runtime.params.strategy,
                                 given, at_limit, reading.truth, pose=pose)
        started = tuple(c for c in supervisor.clamping if c not in previous_clamps)
        return CycleResult(sample, tuple(trips), started,
                           limited.detail if limited is not None and started else "")


def _done_fraction(asked: np.ndarray, sent: np.ndarray) -> float:
    """How much of the asked joint motion was sent: the factor by which the supervisor's
    clamps scaled the command (1 when none acted)."""
    asked_sq = float(asked @ asked)
    return 1.0 if asked_sq == 0.0 else float(asked @ sent) / asked_sq


def twin_cycle(sim: Simulation, limits: SafetyLimits | None = None, *,
               trips: bool = True) -> ControlCycle:
    """The console's cycle on the twin `sim` (its state stays in `sim`), with the
    supervisor's limits (default: the scenario's [safety] table). trips=False: a
    supervisor that only clamps, for a re-simulation that takes trips from a recording.
    """
    if limits is None:
        limits = SafetyLimits.from_scenario_raw(sim.scenario.raw)
    supervisor = Supervisor(limits, sim.robot.joint_lower_mm, sim.robot.joint_upper_mm,
                            trips=trips)
    return ControlCycle(TwinPlant(sim), SimulationRuntime(sim), supervisor)
