"""The digital twin plant: joints, eye, trocar and sensor, advanced one step at a time.

Joint tracking is ideal velocity integration clipped at the joint limits (the paper
ignores PID errors), with an optional first-order lag. Eye-rotation disturbances ramp
the eye's rest orientation linearly over their duration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from controller.kinematics import Pose, RobotKinematics
from controller.twin.eye import Contact, EyeParams, EyeState, solve_contact_floats
from controller.twin.sensor import SensorParams, read_sensor_floats


@dataclass(frozen=True)
class EyeRotation:
    """Turn the eye's rest orientation by angle_rad about axis (base frame, through the
    eye centre), linearly from start_s over duration_s."""

    start_s: float
    duration_s: float
    angle_rad: float
    axis: tuple[float, float, float] = (0.0, -1.0, 0.0)

    def __post_init__(self) -> None:
        if not np.isfinite([self.start_s, self.duration_s, self.angle_rad]).all():
            raise ValueError("eye rotation values must be finite")
        if self.duration_s < 0:
            raise ValueError(f"eye rotation duration_s must be >= 0, got {self.duration_s}")
        if abs(self.angle_rad) > np.pi / 2:
            raise ValueError(f"eye rotation angle_rad must be within +-pi/2, got "
                             f"{self.angle_rad}")
        if not np.linalg.norm(self.axis) > 0:
            raise ValueError("eye rotation axis must be a non-zero vector")

    def rotvec_at(self, t_s: float) -> np.ndarray:
        return np.array(self.rotvec_floats(t_s))

    def rotvec_floats(self, t_s: float) -> tuple[float, float, float]:
        """rotvec_at as Python floats (it runs every twin step)."""
        if self.duration_s == 0:
            progress = 1.0 if t_s >= self.start_s else 0.0
        else:
            progress = (t_s - self.start_s) / self.duration_s
            if progress == progress:  # np.clip(progress, 0, 1) as it chooses: nan stays
                progress = progress if progress > 0.0 else 0.0
                progress = progress if progress < 1.0 else 1.0
        scale = progress * self.angle_rad
        ux, uy, uz = self._unit_axis
        return scale * ux, scale * uy, scale * uz

    @cached_property
    def _unit_axis(self) -> tuple[float, float, float]:
        """The axis over its norm, computed once (the event is frozen)."""
        unit = np.asarray(self.axis, dtype=float) / np.linalg.norm(self.axis)
        return tuple(unit.tolist())  # type: ignore[return-value]


@dataclass(frozen=True)
class PlantParams:
    """eye, sensor: see their modules. joint_lag_s: first-order lag time constant of the
    joint velocity tracking (0 = ideal)."""

    eye: EyeParams = field(default_factory=EyeParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    joint_lag_s: float = 0.0


@dataclass(frozen=True)
class PlantState:
    """step: steps taken; t_s: twin time; q_mm: joints; qdot_mm_s: actual joint velocity
    (for the lag); eye: eye orientation state; at_limit: joints clamped in the last step."""

    step: int
    t_s: float
    q_mm: np.ndarray
    qdot_mm_s: np.ndarray
    eye: EyeState
    at_limit: np.ndarray

    @classmethod
    def initial(cls, q_mm: np.ndarray) -> PlantState:
        return cls(0, 0.0, np.asarray(q_mm, dtype=float).copy(), np.zeros(5), EyeState.rest(),
                   np.zeros(5, dtype=bool))


def eye_disturbance(events: list[EyeRotation], t_s: float) -> np.ndarray:
    """Sum of the disturbance rotation vectors active at t_s (rad)."""
    # From zero, element by element as numpy's zeros(3) + ... adds.
    x, y, z = 0.0, 0.0, 0.0
    for event in events:
        dx, dy, dz = event.rotvec_floats(t_s)
        x, y, z = x + dx, y + dy, z + dz
    return np.array((x, y, z))


def observe(plant: PlantParams, robot: RobotKinematics, state: PlantState,
            events: list[EyeRotation], step_s: float, rng: np.random.Generator, *,
            pose: Pose | None = None) -> tuple[Contact, np.ndarray]:
    """Solve the trocar contact at the current state; return it and the sensor reading.

    pose: robot.pose(state.q_mm) when the caller has it already (one per step)."""
    if pose is None:
        pose = robot.pose(state.q_mm)
    eye_state = EyeState(eye_disturbance(events, state.t_s), state.eye.slip_rotvec,
                         state.eye.yield_mm)
    contact = solve_contact_floats(plant.eye, eye_state, pose.gimbal_a_mm, pose.axis, step_s)
    reading = read_sensor_floats(plant.sensor, contact.force_mN.tolist(), pose.theta_rad, rng)
    return contact, np.array(reading)


def limit_scale(q_mm: Sequence[float] | np.ndarray, dq_mm: Sequence[float] | np.ndarray,
                lower_mm: Sequence[float] | np.ndarray,
                upper_mm: Sequence[float] | np.ndarray) -> float:
    """The largest factor in [0, 1] by which the joint step dq can be scaled so that no
    joint leaves its range.

    Scaling the whole step, rather than clipping joints one by one, keeps the motion's
    direction: an RCM rotation that reaches a bound stops there and stays an RCM
    rotation instead of translating the tool in the trocar. advance passes Python floats
    (numpy scalars make this five-element loop several times slower).
    """
    scale = 1.0
    for q, dq, lo, hi in zip(q_mm, dq_mm, lower_mm, upper_mm, strict=True):
        if dq > 0:
            fraction = (hi - q) / dq
        elif dq < 0:
            fraction = (lo - q) / dq
        else:
            continue
        # min(scale, max(fraction, 0.0)) as Python's min and max choose (a nan fraction
        # leaves scale as it is), without their calls.
        if fraction < 0.0:
            fraction = 0.0
        if fraction < scale:
            scale = fraction
    return scale


def advance(plant: PlantParams, robot: RobotKinematics, state: PlantState, contact: Contact,
            qdot_cmd_mm_s: np.ndarray, step_s: float) -> PlantState:
    """Integrate the joints over one step and carry the eye's slip forward.

    A step that would cross a joint bound is shortened as a whole (limit_scale); the
    joints that reach a bound moving outward are flagged in at_limit.
    """
    # Python floats: for five joints, scalar maths is several times cheaper than numpy's
    # (and the same IEEE operations, so the same numbers).
    command = np.asarray(qdot_cmd_mm_s, dtype=float).tolist()
    if plant.joint_lag_s > 0:
        alpha = min(1.0, step_s / plant.joint_lag_s)
        requested = [v + alpha * (c - v) for v, c in zip(state.qdot_mm_s.tolist(), command,
                                                          strict=True)]
    else:
        requested = command
    q = state.q_mm.tolist()
    lower, upper = robot.joint_lower_mm.tolist(), robot.joint_upper_mm.tolist()
    scale = limit_scale(q, [r * step_s for r in requested], lower, upper)
    qdot = [r * scale for r in requested]
    q_next, at_limit = [], []
    for qj, vj, r, lo, hi in zip(q, qdot, requested, lower, upper, strict=True):
        # min(max(q + v step, lo), hi) as Python's min and max choose, without their calls.
        value = qj + vj * step_s
        if lo > value:
            value = lo
        if hi < value:
            value = hi
        q_next.append(value)
        at_limit.append((value <= lo and r < 0) or (value >= hi and r > 0))
    # Time from the step count, so that long runs do not accumulate rounding.
    return PlantState(state.step + 1, (state.step + 1) * step_s, np.array(q_next),
                      np.array(qdot), contact.state, np.array(at_limit))
