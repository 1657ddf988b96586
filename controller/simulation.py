"""The digital twin in closed loop: plant, sensor, operator and controller, one step at
a time. `Simulation` holds the small mutable state the live console needs; `run_scenario`
runs a scripted scenario headless and returns its trace.

Order within a step k (t = k * step_s): solve the trocar contact and read the sensor at
the current joints, let the controller compute qdot, integrate the joints. The sample of
step k records the state *before* the integration plus the command computed from it.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.clock import TIME_TOLERANCE_S
from controller.kinematics import HpsmKinematics, Pose
from controller.master import Feedback, MasterScript, SweepOperator
from controller.params import ControllerParams
from controller.rbf import RbfApproximator, bandwidth_eq25
from controller.rcm_shift import ShiftState, moved_rcm_point, shift_after_change
from controller.scenario import Scenario
from controller.step import LearningState, OperatorCommand, StepOutput, controller_step
from controller.twin.plant import EyeRotation, PlantState, advance, observe

# Fields only a simulated plant knows; a robot's samples hold None there.
TWIN_ONLY_FIELDS = ("true_force_mN", "trocar_mm", "rcm_error_mm", "eye_rotation")


def _optional_list(value: np.ndarray | None) -> list[Any] | None:
    return None if value is None else value.tolist()


@dataclass(frozen=True)
class Sample:
    """One loop sample. Units in the names; frames: base unless `abc` (sensor).

    true_force_mN, trocar_mm, rcm_error_mm and eye_rotation are known only to the twin
    (TWIN_ONLY_FIELDS): None for a plant that measures only joints and force.
    """

    step: int
    t_s: float
    q_mm: np.ndarray
    qdot_cmd_mm_s: np.ndarray
    tau_abc_mN: np.ndarray
    tau_xyz_mN: np.ndarray
    tau_norm_mN: float
    true_force_mN: np.ndarray | None
    theta_rad: np.ndarray
    theta_rate_rad_s: np.ndarray
    rcm_point_mm: np.ndarray
    pivot_mm: np.ndarray | None
    trocar_mm: np.ndarray | None
    tip_mm: np.ndarray
    gimbal_a_mm: np.ndarray
    tool_axis: np.ndarray
    rcm_error_mm: float | None
    eye_rotation: np.ndarray | None
    master: OperatorCommand
    strategy: str
    module: str
    learning: bool
    kappa_norm: float
    at_limit: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (lists of floats)."""
        tau_abc, tau_xyz = self.tau_abc_mN, self.tau_xyz_mN
        return {
            "step": self.step,
            "t_s": self.t_s,
            "q_mm": self.q_mm.tolist(),
            "qdot_cmd_mm_s": self.qdot_cmd_mm_s.tolist(),
            "force_mN": {"a": tau_abc[0], "b": tau_abc[1], "c": tau_abc[2],
                         "x": tau_xyz[0], "y": tau_xyz[1], "z": tau_xyz[2],
                         "norm": self.tau_norm_mN},
            "true_force_mN": _optional_list(self.true_force_mN),
            "theta_rad": self.theta_rad.tolist(),
            "theta_rate_rad_s": self.theta_rate_rad_s.tolist(),
            "rcm_point_mm": self.rcm_point_mm.tolist(),
            "pivot_mm": None if self.pivot_mm is None else self.pivot_mm.tolist(),
            "trocar_mm": _optional_list(self.trocar_mm),
            "tip_mm": self.tip_mm.tolist(),
            "gimbal_a_mm": self.gimbal_a_mm.tolist(),
            "tool_axis": self.tool_axis.tolist(),
            "rcm_error_mm": self.rcm_error_mm,
            "eye_rotation": _optional_list(self.eye_rotation),
            "master": {"theta1_rad_s": float(self.master.theta_rad_s[0]),
                       "theta2_rad_s": float(self.master.theta_rad_s[1]),
                       "insertion_mm_s": float(self.master.insertion_mm_s)},
            "strategy": self.strategy,
            "module": self.module,
            "learning": self.learning,
            "kappa_norm": self.kappa_norm,
            "at_limit": self.at_limit.tolist(),
        }


def pivot_point(gimbal_a_mm: np.ndarray, axis: np.ndarray, gimbal_a_rate: np.ndarray,
                axis_rate: np.ndarray) -> np.ndarray | None:
    """The effective pivot: the axis point whose lateral velocity is smallest.

    A point at depth s moves laterally by P(A_dot) + s t_dot (t_dot is already lateral);
    the least-squares s is -(t_dot . P(A_dot)) / |t_dot|^2. None when the axis does not
    rotate (no pivot is defined).
    """
    depth = _pivot_depth(axis.tolist(), gimbal_a_rate.tolist(), axis_rate.tolist())
    return None if depth is None else gimbal_a_mm + depth * axis


def _pivot_depth(axis: Sequence[float], gimbal_a_rate: Sequence[float],
                 axis_rate: Sequence[float]) -> float | None:
    """pivot_point's depth below A (None without rotation), on Python floats: for
    3-vectors, scalar maths is several times cheaper than numpy's."""
    (rx, ry, rz), (tx, ty, tz) = axis_rate, axis
    rate_sq = rx * rx + ry * ry + rz * rz
    if rate_sq < 1e-18:
        return None
    vx, vy, vz = gimbal_a_rate
    along = vx * tx + vy * ty + vz * tz
    return -(rx * (vx - along * tx) + ry * (vy - along * ty) + rz * (vz - along * tz)) / rate_sq


def approximator_for(scenario: Scenario, robot: HpsmKinematics) -> RbfApproximator:
    """The RBF approximator a scenario asks for (sigma 0 means Eq. 25)."""
    return _approximator(tuple(robot.joint_lower_mm.tolist()),
                         tuple(robot.joint_upper_mm.tolist()), scenario.rbf.p,
                         scenario.rbf.sigma_mm)


@functools.lru_cache(maxsize=16)
def _approximator(lower_mm: tuple[float, ...], upper_mm: tuple[float, ...], p: int,
                  sigma_mm: float) -> RbfApproximator:
    """approximator_for's, made once per grid (it is frozen; a sweep asks once a run)."""
    lower, upper = np.array(lower_mm), np.array(upper_mm)
    sigma = sigma_mm or bandwidth_eq25(lower, upper, p)
    return RbfApproximator.on_grid(lower, upper, p, sigma)


@dataclass(frozen=True)
class TwinTruth:
    """What only a simulated plant knows about a step (base frame): the noise-free
    force on the tool (mN), the trocar centre (mm), the lateral distance of the tool
    axis from it (mm) and the eye's orientation (3x3)."""

    true_force_mN: np.ndarray
    trocar_mm: np.ndarray
    rcm_error_mm: float
    eye_rotation: np.ndarray


def assemble_sample(step: int, t_s: float, q_mm: np.ndarray, tau_abc_mN: np.ndarray,
                    output: StepOutput, qdot_sent_mm_s: np.ndarray,
                    robot: HpsmKinematics, rcm_point_mm: np.ndarray, strategy: str,
                    command: OperatorCommand, at_limit: np.ndarray,
                    truth: TwinTruth | None, *, pose: Pose | None = None) -> Sample:
    """The sample of one step: the state it started from (q_mm, tau_abc_mN), what the
    controller computed (output), the joint velocity sent to the plant (qdot_sent_mm_s,
    after any supervisor), the operator's command and the joints stopped at a limit.
    Without `truth` (a robot) the TWIN_ONLY_FIELDS are None. pose: robot.pose(q_mm)
    when the caller has it already (one per step)."""
    if pose is None:
        pose = robot.pose(q_mm)
    a, t = pose.gimbal_a_mm, pose.axis
    ax, ay, az = a
    tx, ty, tz = t
    gimbal_a_rate, axis_rate = robot.axis_rates_at(
        t, np.asarray(qdot_sent_mm_s, dtype=float).tolist())
    depth = _pivot_depth(t, gimbal_a_rate, axis_rate)
    tip_depth = robot.d0_mm + pose.q_mm[4]
    true_force, trocar, rcm_error, eye_rotation = (None, None, None, None) if truth is None \
        else (truth.true_force_mN, truth.trocar_mm, truth.rcm_error_mm, truth.eye_rotation)
    # pivot_mm and tip_mm: element by element the same IEEE operations as the arrays'
    # A + s t.
    return Sample(
        step=step, t_s=t_s, q_mm=q_mm, qdot_cmd_mm_s=qdot_sent_mm_s, tau_abc_mN=tau_abc_mN,
        tau_xyz_mN=output.tau_xyz_mN, tau_norm_mN=output.tau_norm_mN,
        true_force_mN=true_force, theta_rad=np.array(pose.theta_rad),
        theta_rate_rad_s=output.theta_rate_rad_s, rcm_point_mm=rcm_point_mm,
        pivot_mm=None if depth is None else np.array(
            (ax + depth * tx, ay + depth * ty, az + depth * tz)),
        trocar_mm=trocar,
        tip_mm=np.array((ax + tip_depth * tx, ay + tip_depth * ty, az + tip_depth * tz)),
        gimbal_a_mm=np.array(a), tool_axis=np.array(t), rcm_error_mm=rcm_error,
        eye_rotation=eye_rotation, master=command, strategy=strategy, module=output.module,
        learning=output.learning, kappa_norm=output.kappa_norm, at_limit=at_limit)


def blocked_step_output(output: StepOutput, learning: LearningState, shift: ShiftState,
                        params: ControllerParams, blocked: bool) -> StepOutput:
    """In rcm-shift, a step a joint limit stopped learns nothing and moves no RCM point
    (`learning` and `shift` as they were before it): its update assumed a motion that did
    not happen. The paper's mode learns on, as the paper does."""
    if not blocked or params.human_caused_mode != "rcm-shift":
        return output
    return replace(output, state=learning, learning=False, shift=shift,
                   rcm_velocity_mm_s=(0.0, 0.0, 0.0))


@dataclass
class Simulation:
    """The twin in closed loop with a controller, stepped by its owner.

    The owner (the headless runner or the console's control thread) calls step() with
    the operator's command; set_params(), rotate_eye(), reset() and reset_learning()
    change the run between steps.
    """

    scenario: Scenario
    params: ControllerParams
    seed: int
    robot: HpsmKinematics = field(init=False)
    approximator: RbfApproximator = field(init=False)

    def __post_init__(self) -> None:
        self.robot = HpsmKinematics(Path(self.scenario.urdf) if self.scenario.urdf else None)
        self.approximator = approximator_for(self.scenario, self.robot)
        self.reset()

    @classmethod
    def from_scenario(cls, scenario: Scenario, strategy: str | None = None,
                      seed: int | None = None) -> Simulation:
        params = scenario.controller if strategy is None else \
            scenario.controller.updated(strategy=strategy)
        return cls(scenario, params, scenario.seed if seed is None else seed)

    @property
    def step_s(self) -> float:
        return self.scenario.step_s

    def reset(self) -> None:
        """Back to the scenario's initial state, learning cleared, noise reseeded."""
        self.rng = np.random.default_rng(self.seed)
        self.plant_state = PlantState.initial(self.scenario.initial_q_mm)
        self.events: list[EyeRotation] = list(self.scenario.events)
        self.learning = LearningState.zeros(self.approximator.n_centres)
        self.shift = ShiftState.initial(self.params.rcm_shift_stiffness_mN_per_mm)
        self.step_index = 0
        self.rcm_point_mm = self.robot.point_on_axis(self.plant_state.q_mm,
                                                     self.params.rcm_depth_mm)

    def reset_learning(self) -> None:
        """W and b back to zero, the rcm-shift stiffness estimate back to its prior (the
        RCM point stays where it is)."""
        self.learning = LearningState.zeros(self.approximator.n_centres)
        self.shift = self.shift.restarted(self.params.rcm_shift_stiffness_mN_per_mm)

    def set_params(self, **changes: Any) -> ControllerParams:
        """Apply a partial parameter change (validated; nothing changes on error).

        A new rcm_depth_mm sets the RCM point in use on the axis at the current pose; the
        rcm-shift state follows `shift_after_change`.
        """
        self.params = self.params.updated(**changes)
        if "rcm_depth_mm" in changes:
            self.rcm_point_mm = self.robot.point_on_axis(self.plant_state.q_mm,
                                                         self.params.rcm_depth_mm)
        self.shift = shift_after_change(self.shift, self.params, changes)
        return self.params

    def rotate_eye(self, angle_rad: float, axis: tuple[float, float, float],
                   duration_s: float) -> EyeRotation:
        """Start an eye rotation now (the surgeon turning the eye)."""
        event = EyeRotation(self.plant_state.t_s, duration_s, angle_rad, axis)
        self.events.append(event)
        return event

    def step(self, command: OperatorCommand) -> Sample:
        state = self.plant_state
        pose = self.robot.pose(state.q_mm)
        contact, reading = observe(self.scenario.plant, self.robot, state, self.events,
                                   self.step_s, self.rng, pose=pose)
        out = controller_step(self.params, self.robot, self.approximator, self.learning,
                              state.q_mm, reading, command, self.step_s, self.rcm_point_mm,
                              pose=pose, shift=self.shift)
        next_state = advance(self.scenario.plant, self.robot, state, contact, out.qdot_mm_s,
                             self.step_s)
        out = blocked_step_output(out, self.learning, self.shift, self.params,
                                  any(next_state.at_limit.tolist()))
        self.learning, self.shift = out.state, out.shift

        sample = assemble_sample(
            self.step_index, state.t_s, state.q_mm, reading, out, out.qdot_mm_s, self.robot,
            self.rcm_point_mm, self.params.strategy, command, next_state.at_limit,
            TwinTruth(contact.force_mN, contact.trocar_mm, contact.offset_mm,
                      contact.eye_rotation), pose=pose)
        self.plant_state = next_state
        self.rcm_point_mm = moved_rcm_point(self.rcm_point_mm, out.rcm_velocity_mm_s,
                                            self.step_s)
        self.step_index += 1
        return sample


def run_scenario(scenario: Scenario, strategy: str | None = None,
                 seed: int | None = None) -> list[Sample]:
    """Run a scripted scenario to its end and return every sample."""
    return run_to_end(Simulation.from_scenario(scenario, strategy, seed))


def run_to_end(sim: Simulation) -> list[Sample]:
    """Step `sim` through its scenario's master (script or sweep) to the end; every
    sample. The simulation is left as the run ends (its learning state, for one)."""
    samples: list[Sample] = []
    master = sim.scenario.master
    if master.kind == "script":
        script = MasterScript(list(master.segments))
        while not script.done(sim.plant_state.t_s):
            samples.append(sim.step(script.command(sim.plant_state.t_s)))
    else:
        sweep = SweepOperator(master.theta_rad_s, master.legs)
        while not sweep.done() and \
                sim.plant_state.t_s < master.max_duration_s - TIME_TOLERANCE_S:
            sample = sim.step(sweep.command())
            samples.append(sample)
            sweep.observe(Feedback(sample.at_limit, sample.theta_rate_rad_s))
    return samples
