"""The controller's side of a control loop, apart from any plant.

- `ControllerRuntime`: the controller's mutable state (parameters, the RCM point in
  use, the learned W and b, the rcm-shift module's state) and its step, whose learning
  and RCM move the caller `commit`s.
- `SimulationRuntime`: the same, with its state kept in a `Simulation` (the twin).
- `held_output`: the report of a step the supervisor holds (zero command, no learning).

Units: mm, mN, rad, s; base frame (z up) unless a name says abc (sensor frame).
Why and how: docs/modules.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.forces import sensor_to_base
from controller.kinematics import HpsmKinematics, Pose
from controller.params import ControllerParams
from controller.rbf import RbfApproximator
from controller.rcm_shift import ShiftState, moved_rcm_point, shift_after_change
from controller.scenario import Scenario
from controller.simulation import Simulation, approximator_for
from controller.step import LearningState, OperatorCommand, StepOutput, controller_step


class ControllerRuntime:
    """Parameters, RCM point in use (mm, base frame), learned W, b and the rcm-shift
    state of one loop."""

    def __init__(self, robot: HpsmKinematics, approximator: RbfApproximator,
                 params: ControllerParams, rcm_point_mm: np.ndarray) -> None:
        self.robot = robot
        self.approximator = approximator
        self.params = params
        self.rcm_point_mm = np.asarray(rcm_point_mm, dtype=float)
        self.learning = LearningState.zeros(approximator.n_centres)
        self.shift = ShiftState.initial(params.rcm_shift_stiffness_mN_per_mm)

    @classmethod
    def for_scenario(cls, scenario: Scenario, q_mm: np.ndarray,
                     params: ControllerParams | None = None) -> ControllerRuntime:
        """A fresh runtime for `scenario`, its RCM point placed on the axis at q_mm."""
        robot = HpsmKinematics(Path(scenario.urdf) if scenario.urdf else None)
        params = scenario.controller if params is None else params
        return cls(robot, approximator_for(scenario, robot), params,
                   robot.point_on_axis(np.asarray(q_mm, dtype=float), params.rcm_depth_mm))

    def step(self, q_mm: np.ndarray, tau_abc_mN: np.ndarray, command: OperatorCommand,
             step_s: float, *, pose: Pose | None = None) -> StepOutput:
        """The controller's command for one step; the learning is kept only on commit.
        pose: robot.pose(q_mm), if the caller has it already."""
        return controller_step(self.params, self.robot, self.approximator, self.learning,
                               q_mm, tau_abc_mN, command, step_s, self.rcm_point_mm,
                               pose=pose, shift=self.shift)

    def commit(self, output: StepOutput, step_s: float, done_fraction: float = 1.0) -> None:
        """Keep the learning and the RCM move of a step whose command went to the plant,
        `done_fraction` of it (a supervisor's clamp)."""
        self.learning, self.shift = output.state, output.shift.done(done_fraction)
        self.rcm_point_mm = moved_rcm_point(self.rcm_point_mm, output.rcm_velocity_mm_s,
                                            step_s, done_fraction)

    def set_params(self, q_mm: np.ndarray, **changes: Any) -> ControllerParams:
        """A partial parameter change (validated; nothing changes on error). A new
        rcm_depth_mm places the RCM point on the axis at the current joints q_mm."""
        self.params = self.params.updated(**changes)
        if "rcm_depth_mm" in changes:
            self.rcm_point_mm = self.robot.point_on_axis(q_mm, self.params.rcm_depth_mm)
        self.shift = shift_after_change(self.shift, self.params, changes)
        return self.params

    def reset_learning(self) -> None:
        """W and b back to zero, the stiffness estimate back to its prior (the RCM point
        stays where it is)."""
        self.learning = LearningState.zeros(self.approximator.n_centres)
        self.shift = self.shift.restarted(self.params.rcm_shift_stiffness_mN_per_mm)


class SimulationRuntime(ControllerRuntime):
    """The runtime of the in-process twin: its state is `sim`'s own (params, learning,
    rcm_point_mm), so the twin's snapshot and re-simulation read the loop's state."""

    def __init__(self, sim: Simulation) -> None:  # state lives in sim: no super().__init__
        self.sim = sim

    @property  # type: ignore[override]
    def robot(self) -> HpsmKinematics:
        return self.sim.robot

    @property  # type: ignore[override]
    def approximator(self) -> RbfApproximator:
        return self.sim.approximator

    @property  # type: ignore[override]
    def params(self) -> ControllerParams:
        return self.sim.params

    @params.setter
    def params(self, value: ControllerParams) -> None:
        self.sim.params = value

    @property  # type: ignore[override]
    def learning(self) -> LearningState:
        return self.sim.learning

    @learning.setter
    def learning(self, value: LearningState) -> None:
        self.sim.learning = value

    @property  # type: ignore[override]
    def shift(self) -> ShiftState:
        return self.sim.shift

    @shift.setter
    def shift(self, value: ShiftState) -> None:
        self.sim.shift = value

    @property  # type: ignore[override]
    def rcm_point_mm(self) -> np.ndarray:
        return self.sim.rcm_point_mm

    @rcm_point_mm.setter
    def rcm_point_mm(self, value: np.ndarray) -> None:
        self.sim.rcm_point_mm = value

    def set_params(self, q_mm: np.ndarray, **changes: Any) -> ControllerParams:
        # Simulation.set_params places a new RCM point at the twin's own joints (q_mm).
        return self.sim.set_params(**changes)


def held_output(runtime: ControllerRuntime, q_mm: np.ndarray,
                tau_abc_mN: np.ndarray) -> StepOutput:
    """The controller's report for a step held by the supervisor: zero joint velocity,
    no learning, module idle; the force as measured."""
    return StepOutput(
        qdot_mm_s=np.zeros(5), state=runtime.learning, module="idle", learning=False,
        tau_xyz_mN=sensor_to_base(tau_abc_mN, runtime.robot.angles(q_mm)),
        tau_norm_mN=float(np.linalg.norm(tau_abc_mN)), theta_rate_rad_s=np.zeros(2),
        kappa_norm=0.0, shift=runtime.shift)
