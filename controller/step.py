"""One control step: measured joints and force plus the operator command in, joint
velocities and diagnostics out. Pure: no I/O, no clocks, no hidden state; the learning
state goes in and a new one comes out.

The three strategies share the same RCM rotation qdot = (Jinv[:, 3:5] + kappa) thetadot
(+ insertion along the tool axis):
- fixed: kappa = 0 and thetadot = the operator's command (traditional software RCM);
- adaptive: the paper's method. Robot-caused module: a rotation command is present and
  |tau| > beta; learn with the operator's thetadot. Human-caused module: no rotation
  command and |tau| > beta + c; rotate with the Eq. 3 rates and learn with them (or,
  with human_caused_mode "rcm-shift", move the RCM point toward the force:
  controller.rcm_shift);
- airs: kappa = 0 and thetadot_0 = thetadot + V (Eq. 26-27) while |tau| > beta.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.forces import human_caused_rates, sensor_to_base_floats
from controller.kernels import kappa, kappa_at, learned
from controller.kinematics import JacobianRows, Pose, RobotKinematics
from controller.params import ControllerParams
from controller.rbf import RbfApproximator
from controller.rcm_shift import ShiftState, shift_velocity
from controller.update_law import weight_bias_update

MODULES = ("idle", "robot-caused", "human-caused", "rcm-shift", "airs")

# Eq. 27's fixed magnitude: 0.005 rad/s per unit of C.
AIRS_LITERAL_RATE_RAD_S = 0.005


@dataclass(frozen=True)
class OperatorCommand:
    """The master's command: RCM angle rates (rad/s) and insertion speed (mm/s)."""

    theta_rad_s: np.ndarray
    insertion_mm_s: float = 0.0

    @classmethod
    def zero(cls) -> OperatorCommand:
        return cls(np.zeros(2), 0.0)


@dataclass(frozen=True)
class LearningState:
    """The approximator's weights W (5, 2, k) and bias b (5, 2), in mm/rad."""

    weights: np.ndarray
    bias: np.ndarray

    @classmethod
    def zeros(cls, n_centres: int) -> LearningState:
        return cls(np.zeros((5, 2, n_centres)), np.zeros((5, 2)))


@dataclass(frozen=True)
class StepOutput:
    """What one step returns.

    qdot_mm_s: joint velocity command (mm/s).
    state: the learning state after this step's update.
    module: one of MODULES.
    learning: whether W and b were updated this step.
    tau_xyz_mN, tau_norm_mN: the measured force in the base frame and its norm.
    theta_rate_rad_s: the angle rates actually commanded (after AIRS or Eq. 3).
    kappa_norm: Frobenius norm of kappa(q) used this step (mm/rad).
    shift: the rcm-shift module's state after this step.
    rcm_velocity_mm_s: how fast the RCM point in use moves this step (base frame; zero
        but in the rcm-shift module).
    """

    qdot_mm_s: np.ndarray
    state: LearningState
    module: str
    learning: bool
    tau_xyz_mN: np.ndarray
    tau_norm_mN: float
    theta_rate_rad_s: np.ndarray
    kappa_norm: float
    shift: ShiftState
    rcm_velocity_mm_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _bounded(d_weights: np.ndarray, d_bias: np.ndarray, features: np.ndarray,
             limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale an update so that |Delta kappa| <= limit (the optional safeguard)."""
    if limit <= 0:
        return d_weights, d_bias
    step_norm = float(np.linalg.norm(d_weights @ features + d_bias))
    if step_norm <= limit:
        return d_weights, d_bias
    scale = limit / step_norm
    return d_weights * scale, d_bias * scale


def rcm_depth(robot: RobotKinematics, q_mm: np.ndarray, rcm_point_mm: np.ndarray) -> float:
    """Depth (mm) below A, along the tool axis, of the axis point nearest the RCM point."""
    return _rcm_depth(robot.pose(q_mm), rcm_point_mm)


def _rcm_depth(pose: Pose, rcm_point_mm: np.ndarray) -> float:
    (ax, ay, az), (tx, ty, tz) = pose.gimbal_a_mm, pose.axis
    px, py, pz = np.asarray(rcm_point_mm, dtype=float).tolist()
    return (px - ax) * tx + (py - ay) * ty + (pz - az) * tz


def rotation_columns(jac: np.ndarray | JacobianRows) -> list[tuple[float, float]]:
    """Columns 3-4 of inv(J) (the joint motion per unit theta1dot, theta2dot), as five
    rows of Python floats.

    J's angle rows are (du, 0, -du, 0, 0) and (0, dv, 0, -dv, 0) (the RCM angles depend
    on q1 - q3 and q2 - q4 only), so a column x with J x = e_3 has x3 = x1 - 1 / du,
    x4 = x2, and its translation rows T x = 0 leave one 3x3 system for (x1, x2, x5):
    M = [T0 + T2, T1 + T3, T4], M (x1, x2, x5) = T2 / du; e_4 likewise with T3 / dv.
    The 5x5 inverse is several times the cost of this (Cramer's rule on floats).
    """
    (a0, a1, a2, a3, a4), (b0, b1, b2, b3, b4), (c0, c1, c2, c3, c4), (du, *_), \
        (_, dv, *_) = jac.tolist() if isinstance(jac, np.ndarray) else jac
    m0 = (a0 + a2, b0 + b2, c0 + c2)
    m1 = (a1 + a3, b1 + b3, c1 + c3)
    # inv(M)'s rows are the cross products m1 x m2, m2 x m0, m0 x m1 over det(M).
    (p0, p1, p2), (q0, q1, q2), (r0, r1, r2) = (_cross(m1, (a4, b4, c4)),
                                                _cross((a4, b4, c4), m0), _cross(m0, m1))
    det = m0[0] * p0 + m0[1] * p1 + m0[2] * p2
    scale_a, scale_b = 1.0 / (det * du), 1.0 / (det * dv)
    x1_a = (p0 * a2 + p1 * b2 + p2 * c2) * scale_a
    x2_a = (q0 * a2 + q1 * b2 + q2 * c2) * scale_a
    x5_a = (r0 * a2 + r1 * b2 + r2 * c2) * scale_a
    x1_b = (p0 * a3 + p1 * b3 + p2 * c3) * scale_b
    x2_b = (q0 * a3 + q1 * b3 + q2 * c3) * scale_b
    x5_b = (r0 * a3 + r1 * b3 + r2 * c3) * scale_b
    return [(x1_a, x1_b), (x2_a, x2_b), (x1_a - 1.0 / du, x1_b), (x2_a, x2_b - 1.0 / dv),
            (x5_a, x5_b)]


def _cross(u: tuple[float, float, float],
           v: tuple[float, float, float]) -> tuple[float, float, float]:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def controller_step(params: ControllerParams, robot: RobotKinematics,
                    approximator: RbfApproximator, state: LearningState, q_mm: np.ndarray,
                    tau_abc_mN: np.ndarray, command: OperatorCommand, step_s: float,
                    rcm_point_mm: np.ndarray, *, pose: Pose | None = None,
                    shift: ShiftState | None = None) -> StepOutput:
    """Compute the joint velocity command for one step of length step_s (s).

    rcm_point_mm: the RCM point in use (gamma hat), fixed in the base frame but for the
    rcm-shift module's moves. Its depth below A changes as the tool tilts (A stays in
    its stage's plane), so the Jacobian is taken at the depth it has now.
    pose: robot.pose(q_mm) when the caller has it already (one per step).
    shift: the rcm-shift module's state (None: as at the start of a run).
    """
    if pose is None:
        pose = robot.pose(q_mm)
    tau_abc = np.asarray(tau_abc_mN, dtype=float).tolist()
    tau_xyz_floats = sensor_to_base_floats(tau_abc, pose.theta_rad)
    tau_xyz = np.array(tau_xyz_floats)
    tau_a, tau_b, tau_c = tau_abc
    tau_norm = math.sqrt(tau_a * tau_a + tau_b * tau_b + tau_c * tau_c)
    # The Jacobian's rows as Python floats (rotation_columns and the update law work on
    # them).
    jac = robot.jacobian_rows(pose, _rcm_depth(pose, rcm_point_mm))

    operator_rate = np.asarray(command.theta_rad_s, dtype=float)
    rate_1, rate_2 = operator_rate.tolist()
    rotating = math.sqrt(rate_1 * rate_1 + rate_2 * rate_2) > params.rotation_deadband_rad_s
    rate = operator_rate
    module = "idle"
    learning = False
    new_state = state
    kappa_now: np.ndarray | None = None
    if shift is None:
        shift = ShiftState.initial(params.rcm_shift_stiffness_mN_per_mm)
    velocity = (0.0, 0.0, 0.0)

    if params.strategy == "adaptive":
        shifting = params.human_caused_mode == "rcm-shift"
        if shifting:
            velocity, shift = shift_velocity(
                shift, tuple(tau_xyz.tolist()), tau_norm, pose.axis, params.beta_mN,
                params.c_mN, params.rcm_shift_stiffness_mN_per_mm,
                params.rcm_shift_time_constant_s, params.rcm_shift_max_speed_mm_s,
                params.rcm_shift_max_offset_mm, step_s, not rotating)
        if rotating and tau_norm > params.beta_mN:
            module = "robot-caused"
        elif shifting and shift.active:
            module = "rcm-shift"
        elif not shifting and not rotating and tau_norm > params.beta_mN + params.c_mN:
            module = "human-caused"
            rate = human_caused_rates(tau_xyz, params.thetadot_max_rad_s)
        grid = approximator.five_joint_grid
        limit = params.max_kappa_step_mm_per_rad
        if module in ("robot-caused", "human-caused"):
            learning = True
            if grid is not None and limit <= 0:
                # Eq. 23's update and kappa in one pass over W (compiled: controller.kernels).
                weights, bias, kappa_now = learned(
                    q_mm, *grid, state.weights, state.bias, tau_xyz_floats, jac[:3],
                    tuple(rate.tolist()), step_s, params.learning_gain)
            else:
                features = approximator.features(q_mm)
                d_weights, d_bias = weight_bias_update(tau_xyz_floats, jac[:3], features,
                                                       rate.tolist(), step_s,
                                                       params.learning_gain)
                d_weights, d_bias = _bounded(d_weights, d_bias, features, limit)
                # d_weights is a fresh array: adding into it leaves the input state
                # untouched.
                d_weights += state.weights
                weights, bias = d_weights, state.bias + d_bias
                kappa_now = kappa(weights, bias, features)
            new_state = LearningState(weights, bias)
        elif grid is not None:
            kappa_now = kappa_at(q_mm, *grid, state.weights, state.bias)
        else:
            kappa_now = kappa(state.weights, state.bias, approximator.features(q_mm))
    elif params.strategy == "airs" and tau_norm > params.beta_mN:
        module = "airs"
        if params.airs_variant == "literal":
            magnitude = np.full(2, AIRS_LITERAL_RATE_RAD_S)
        else:
            magnitude = np.abs(operator_rate)
        rate = operator_rate + params.airs_C * magnitude * np.sign(tau_xyz[:2])

    # (Jinv[:, 3:5] + kappa) thetadot on Python floats (ten products).
    columns = rotation_columns(jac)
    if kappa_now is not None:
        kappa_rows = kappa_now.tolist()
        columns = [(x1 + k1, x2 + k2) for (x1, x2), (k1, k2) in zip(columns, kappa_rows,
                                                                    strict=True)]
        kappa_norm = math.hypot(*(k for row in kappa_rows for k in row))
    else:
        kappa_norm = 0.0
    theta1_rate, theta2_rate = rate.tolist()
    qdot = [x1 * theta1_rate + x2 * theta2_rate for x1, x2 in columns]
    # Insertion: the joint motion that moves the tool point at the RCM along the axis
    # only, Jinv [J_t e5; 0; 0]. The angle rows of J do not depend on q5, so that vector
    # is J e5 and the motion is e5 itself: q5 alone, at the commanded speed.
    qdot[4] += command.insertion_mm_s
    if velocity != (0.0, 0.0, 0.0):
        # The joint motion that moves the tool point at the RCM by `velocity` and turns
        # nothing: inv(J) (velocity, 0, 0), a translation of the whole tool.
        qdot = (np.array(qdot) + np.linalg.solve(np.array(jac),
                                                 np.array((*velocity, 0.0, 0.0)))).tolist()
    return StepOutput(np.array(qdot), new_state, module, learning, tau_xyz, tau_norm, rate,
                      kappa_norm, shift, velocity)
