"""HPSM kinematics: tool axis, RCM angles and the 5x5 RCM Jacobian.

`HpsmKinematics` is the robot model (a `RobotKinematics`: what the controller, the twin
and the scene need); `Pose` is what a step needs of a joint vector. Base frame: x, y
horizontal, z up, origin at the lower gimbal A at home; mm and rad (the URDF is in m).
Joints q = [q1..q5] in mm; RCM angles theta1 = atan((q1 - q3) / h),
theta2 = atan((q2 - q4) / h); J(a, q) maps qdot (mm/s) to [velocity of the axis point
at depth a below A (mm/s, 3); theta1dot, theta2dot (rad/s)].
Why and how: docs/modules.md.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import pinocchio as pin

MM_PER_M = 1000.0


class Pose(NamedTuple):
    """What a step needs of a joint vector, as Python floats: computed once per step
    (HpsmKinematics.pose) and passed to the controller, the twin and the sample builder,
    which would otherwise each recompute it from q."""

    q_mm: tuple[float, float, float, float, float]
    theta_rad: tuple[float, float]
    gimbal_a_mm: tuple[float, float, float]
    axis: tuple[float, float, float]


JacobianRows = tuple[tuple[float, float, float, float, float], ...]


class RobotKinematics(Protocol):
    """What the controller, the twin and the scene need from a robot model."""

    joint_lower_mm: np.ndarray
    joint_upper_mm: np.ndarray

    def angles(self, q_mm: np.ndarray) -> np.ndarray:
        """RCM angles [theta1, theta2] in rad."""
        ...

    def tool_axis(self, q_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower gimbal A in mm, unit tool axis t pointing into the eye), base frame."""
        ...

    def pose(self, q_mm: np.ndarray) -> Pose:
        """q, the RCM angles, A and t as Python floats (the same numbers as angles and
        tool_axis)."""
        ...

    def jacobian(self, q_mm: np.ndarray, rcm_depth_mm: float) -> np.ndarray:
        """5x5 RCM Jacobian at the axis point rcm_depth_mm below A."""
        ...

    def jacobian_rows(self, pose: Pose, rcm_depth_mm: float) -> JacobianRows:
        """jacobian at the pose's q, as five rows of Python floats."""
        ...

    def axis_rates(self, q_mm: np.ndarray,
                   qdot_mm_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(velocity of A in mm/s, rate of change of the unit axis t in 1/s)."""
        ...

    def urdf_configuration(self, q_mm: np.ndarray) -> np.ndarray:
        """Actuated-joint values in URDF order (metres, radians) for display."""
        ...


def _floats(q_mm: np.ndarray) -> list[float]:
    """q as Python floats. The per-step maths here works on scalars: for vectors of two
    to five elements, Python arithmetic is several times cheaper than numpy calls."""
    return np.asarray(q_mm, dtype=float).tolist()


@functools.cache
def default_urdf_path() -> Path:
    """The HPSM URDF shipped inside the package."""
    return Path(str(resources.files("controller") / "robots" / "hpsm.urdf"))


def _file_key(path: Path) -> tuple[int, int, int, int]:
    """A URDF file as it is now: which file (device and inode, whatever the path to it),
    its modification time and size; one stat."""
    stat = os.stat(path)
    return stat.st_dev, stat.st_ino, stat.st_mtime_ns, stat.st_size


# URDFs that passed HpsmKinematics' check, by _file_key: the first instance built from
# each, whose read-only parts the next ones share.
_CHECKED_MODELS: dict[tuple[int, int, int, int], HpsmKinematics] = {}
_MAX_CACHED_MODELS = 16

# The check's poses: joint fractions of the range (q1, q2, q3, q4, q5; off-centre and
# tilted both ways) and the depth below A in gimbal spacings.
_CHECK_POSES = (((0.40, 0.62, 0.58, 0.35, 0.30), 0.7),
                ((0.63, 0.45, 0.36, 0.60, 0.75), 1.3),
                ((0.55, 0.38, 0.47, 0.66, 0.50), 2.0))
_CHECK_RTOL = 1e-9


@dataclass(frozen=True)
class _ChainIndex:
    lower_x: int
    lower_y: int
    theta1: int
    theta2: int
    insertion: int
    upper_x: int
    upper_y: int


class HpsmKinematics:
    """Kinematics of the two-point HPSM, backed by Pinocchio.

    h_mm (gimbal spacing) and d0_mm (tip offset at q5 = 0) are read from the URDF, so
    a different build of the same design only needs another URDF.
    """

    def __init__(self, urdf_path: Path | None = None) -> None:
        path = urdf_path or default_urdf_path()
        # A URDF already parsed and checked (below) is not parsed again: the model and
        # what is read from it are only read, never changed, so instances share them
        # (a sweep builds one a run); each has its own Data.
        key = _file_key(path)
        cached = _CHECKED_MODELS.get(key)
        if cached is not None:
            self.__dict__.update(cached.__dict__)
            self.urdf_path = path
            self.urdf_joint_names = list(cached.urdf_joint_names)
            self.data = self.model.createData()
            return
        self.urdf_path = path
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()

        def idx(name: str) -> int:
            return int(self.model.idx_qs[self.model.getJointId(name)])

        self._i = _ChainIndex(
            idx("lower_x"), idx("lower_y"), idx("gimbal_theta1"), idx("gimbal_theta2"),
            idx("insertion"), idx("upper_x"), idx("upper_y"),
        )
        self.h_mm = float(self.model.jointPlacements[self.model.getJointId("upper_x")]
                          .translation[2] * MM_PER_M)
        tip_frame = self.model.frames[self.model.getFrameId("tip_link")]
        self.d0_mm = float(-tip_frame.placement.translation[2] * MM_PER_M)
        self._needle_frame = self.model.getFrameId("needle_link")
        if not self.model.frames[self._needle_frame].placement.isIdentity():
            raise ValueError("the needle_link frame must sit at its joint's origin")
        # Where each of (q1, q2, phi_a, phi_b, q5, q3, q4) goes in Pinocchio's q; the
        # first five are the serial chain's Jacobian columns.
        cfg_index = np.array([self._i.lower_x, self._i.lower_y, self._i.theta1,
                              self._i.theta2, self._i.insertion, self._i.upper_x,
                              self._i.upper_y])
        if sorted(cfg_index.tolist()) != list(range(self.model.nq)):
            raise ValueError("the URDF must have exactly the HPSM's seven one-dof joints")
        # Pinocchio's q lists, at each of its indices, which of the seven values above.
        self._cfg_order = np.argsort(cfg_index).tolist()
        chain = cfg_index[:5]
        # A slice when the chain's columns are contiguous and in order (they are for
        # the shipped URDF): slicing is cheaper than fancy indexing.
        self._chain_cols: slice | np.ndarray = (
            slice(int(chain[0]), int(chain[0]) + 5)
            if np.array_equal(chain, np.arange(chain[0], chain[0] + 5)) else chain)

        lower = self.model.lowerPositionLimit * MM_PER_M
        upper = self.model.upperPositionLimit * MM_PER_M
        order = [self._i.lower_x, self._i.lower_y, self._i.upper_x, self._i.upper_y,
                 self._i.insertion]
        self.joint_lower_mm = np.array([lower[k] for k in order])
        self.joint_upper_mm = np.array([upper[k] for k in order])
        self.joint_lower_mm.flags.writeable = False  # shared by the instances
        self.joint_upper_mm.flags.writeable = False
        # Joint names in URDF order of the actuated joints, for ViserUrdf.
        self.urdf_joint_names = [self.model.names[j] for j in range(1, self.model.njoints)]
        self._check_closed_form()
        if len(_CHECKED_MODELS) >= _MAX_CACHED_MODELS:
            _CHECKED_MODELS.clear()
        _CHECKED_MODELS[key] = self

    def _check_closed_form(self) -> None:
        """The per-step maths is the HPSM's closed form (jacobian, tool_axis), not
        Pinocchio's: hold jacobian against urdf_jacobian, the loaded chain's, at a few
        fixed poses inside the joint range, so that a URDF whose chain differs from the
        HPSM's fails here instead of moving the robot wrongly."""
        lower, upper = self.joint_lower_mm, self.joint_upper_mm
        for fractions, depth_factor in _CHECK_POSES:
            q = lower + np.array(fractions) * (upper - lower)
            depth = depth_factor * self.h_mm
            closed = self.jacobian(q, depth)
            reference = self.urdf_jacobian(q, depth)
            scale = float(np.max(np.abs(reference)))
            error = np.abs(closed - reference)
            if not float(np.max(error)) <= _CHECK_RTOL * scale:
                row, col = np.unravel_index(int(np.argmax(error)), error.shape)
                raise ValueError(
                    f"{self.urdf_path}: the URDF's chain is not the HPSM's: its RCM "
                    f"Jacobian (Pinocchio) and the closed form differ by "
                    f"{float(np.max(error)) / scale:.2e} of its largest entry at "
                    f"q = {np.round(q, 3).tolist()} mm, depth {depth:g} mm (row {row}, "
                    f"column {col}: {reference[row, col]:.6g} vs {closed[row, col]:.6g})")

    # ---- coordinates -------------------------------------------------------------

    def angles(self, q_mm: np.ndarray) -> np.ndarray:
        q1, q2, q3, q4, _ = _floats(q_mm)
        return np.array([math.atan((q1 - q3) / self.h_mm), math.atan((q2 - q4) / self.h_mm)])

    def pose(self, q_mm: np.ndarray) -> Pose:
        q1, q2, q3, q4, q5 = _floats(q_mm)
        h = self.h_mm
        return Pose((q1, q2, q3, q4, q5), (math.atan((q1 - q3) / h), math.atan((q2 - q4) / h)),
                    (q1, q2, 0.0), self._axis(q1 - q3, q2 - q4))

    def pinocchio_configuration(self, q_mm: np.ndarray) -> np.ndarray:
        """Pinocchio's q (metres, radians) for joint vector q_mm.

        The gimbal turns about -y by phi_a = theta1, then about the rotated x by
        phi_b = atan(tan(theta2) cos(theta1)), which points the axis along
        (tan theta1, tan theta2, -1).
        """
        q1, q2, q3, q4, q5 = _floats(q_mm)
        h = self.h_mm
        phi_a = math.atan((q1 - q3) / h)
        phi_b = math.atan((q2 - q4) / h * math.cos(phi_a))
        values = (q1 / MM_PER_M, q2 / MM_PER_M, phi_a, phi_b, q5 / MM_PER_M, q3 / MM_PER_M,
                  q4 / MM_PER_M)
        return np.array([values[k] for k in self._cfg_order])

    def urdf_configuration(self, q_mm: np.ndarray) -> np.ndarray:
        return self.pinocchio_configuration(q_mm)

    def joints_from_pose(self, a_mm: np.ndarray, theta_rad: np.ndarray,
                         insertion_mm: float) -> np.ndarray:
        """Inverse map: lower gimbal position (x, y), RCM angles and q5 to q (mm)."""
        tan_t = np.tan(theta_rad)
        return np.array([a_mm[0], a_mm[1], a_mm[0] - self.h_mm * tan_t[0],
                         a_mm[1] - self.h_mm * tan_t[1], insertion_mm])

    # ---- forward kinematics ------------------------------------------------------

    def tool_axis(self, q_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The closed form of the URDF's chain (tests check it against Pinocchio's forward
        # kinematics); it runs several times a step, so it avoids a Pinocchio round trip.
        q1, q2, q3, q4, _ = _floats(q_mm)
        return np.array([q1, q2, 0.0]), np.array(self._axis(q1 - q3, q2 - q4))

    def _axis(self, dx: float, dy: float) -> tuple[float, float, float]:
        """The unit tool axis for A - B = (dx, dy, -h), as Python floats."""
        length = math.sqrt(dx * dx + dy * dy + self.h_mm * self.h_mm)
        return dx / length, dy / length, -self.h_mm / length

    def point_on_axis(self, q_mm: np.ndarray, depth_mm: float) -> np.ndarray:
        """The axis point depth_mm below A (mm, base frame)."""
        gimbal_a, axis = self.tool_axis(q_mm)
        return gimbal_a + depth_mm * axis

    def tip(self, q_mm: np.ndarray) -> np.ndarray:
        return self.point_on_axis(q_mm, self.d0_mm + q_mm[4])

    def axis_rates(self, q_mm: np.ndarray,
                   qdot_mm_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q1, q2, q3, q4, _ = _floats(q_mm)
        gimbal_a_rate, axis_rate = self.axis_rates_at(self._axis(q1 - q3, q2 - q4),
                                                      _floats(qdot_mm_s))
        return np.array(gimbal_a_rate), np.array(axis_rate)

    def axis_rates_at(self, axis: tuple[float, float, float], qdot_mm_s: list[float],
                      ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """axis_rates for the unit axis t and qdot, as Python floats."""
        v1, v2, v3, v4, _ = qdot_mm_s
        tx, ty, tz = axis
        length = self.h_mm / -tz
        # The relative velocity of A and B is lateral (both move in their planes);
        # t_dot is its part normal to t, over |A - B|.
        rx, ry = v1 - v3, v2 - v4
        along = rx * tx + ry * ty
        return (v1, v2, 0.0), ((rx - along * tx) / length, (ry - along * ty) / length,
                               -along * tz / length)

    # ---- Jacobian ----------------------------------------------------------------

    def jacobian(self, q_mm: np.ndarray, rcm_depth_mm: float) -> np.ndarray:
        q1, q2, q3, q4, _ = _floats(q_mm)
        return np.array(self._jacobian_rows(q1 - q3, q2 - q4, rcm_depth_mm))

    def jacobian_rows(self, pose: Pose, rcm_depth_mm: float) -> JacobianRows:
        q1, q2, q3, q4, _ = pose.q_mm
        return self._jacobian_rows(q1 - q3, q2 - q4, rcm_depth_mm)

    def _jacobian_rows(self, dx: float, dy: float, rcm_depth_mm: float) -> JacobianRows:
        """The closed form for A - B = (dx, dy, -h) (tests, and the check at load, hold it
        against urdf_jacobian, Pinocchio's): it runs every control step, and Pinocchio's
        frame Jacobian is most of its cost."""
        h = self.h_mm
        length = math.sqrt(dx * dx + dy * dy + h * h)
        tx, ty, tz = dx / length, dy / length, -h / length
        # The material point p = A + a t, with A = (q1, q2, 0) and t = (dx, dy, -h) / L:
        # dp/d(dx) = a (e_x - t_x t) / L and dp/d(dy) = a (e_y - t_y t) / L; q1 and q2
        # also move A, q3 and q4 enter with a minus sign, and q5 moves p along t.
        s = rcm_depth_mm / length
        nx, ny, nz = s * (1.0 - tx * tx), -s * tx * ty, -s * tx * tz
        mx, my, mz = -s * ty * tx, s * (1.0 - ty * ty), -s * ty * tz
        # The angle rows: theta_i = atan of the gimbals' offset over h.
        u, v = dx / h, dy / h
        du = 1.0 / (h * (1.0 + u * u))
        dv = 1.0 / (h * (1.0 + v * v))
        return ((1.0 + nx, mx, -nx, -mx, tx),
                (ny, 1.0 + my, -ny, -my, ty),
                (nz, mz, -nz, -mz, tz),
                (du, 0.0, -du, 0.0, 0.0),
                (0.0, dv, 0.0, -dv, 0.0))

    def urdf_jacobian(self, q_mm: np.ndarray, rcm_depth_mm: float) -> np.ndarray:
        """jacobian from Pinocchio's frame Jacobian of the URDF chain (its check)."""
        q1, q2, q3, q4, q5 = _floats(q_mm)
        frame_jac = pin.computeFrameJacobian(self.model, self.data,
                                             self.pinocchio_configuration(q_mm),
                                             self._needle_frame, pin.LOCAL_WORLD_ALIGNED)
        # Rows (v; omega) of the needle frame origin o, columns the serial chain's
        # coordinates (lower_x, lower_y, phi_a, phi_b, insertion) in m or rad.
        vx, vy, vz, wx, wy, wz = frame_jac[:, self._chain_cols].tolist()
        # The material point p at depth a below A is (a - q5) further along the axis
        # than o: v_p = v_o + omega x (p - o). Its Jacobian columns, P (m/m, m/rad):
        tx, ty, tz = self._axis(q1 - q3, q2 - q4)
        reach = (rcm_depth_mm - q5) / MM_PER_M
        rx, ry, rz = reach * tx, reach * ty, reach * tz
        px = [v + w_y * rz - w_z * ry for v, w_y, w_z in zip(vx, wy, wz, strict=True)]
        py = [v + w_z * rx - w_x * rz for v, w_z, w_x in zip(vy, wz, wx, strict=True)]
        pz = [v + w_x * ry - w_y * rx for v, w_x, w_y in zip(vz, wx, wy, strict=True)]

        # J_t = P d(chain)/dq. The chain's prismatic coordinates are q1, q2, q5 (m/mm);
        # phi_a = atan(u), phi_b = atan(v cos(phi_a)) with u = (q1 - q3) / h,
        # v = (q2 - q4) / h depend on q1..q4 (rad/mm). Scaled to mm/mm, J_t's columns:
        # [P0 + a P2 + c P3, P1 + b P3, -(a P2 + c P3), -b P3, P4].
        h = self.h_mm
        u = (q1 - q3) / h
        v = (q2 - q4) / h
        phi_a = math.atan(u)
        cos_a, sin_a = math.cos(phi_a), math.sin(phi_a)
        d_phi_a = 1.0 / (h * (1.0 + u * u))
        w = v * cos_a
        d_phi_b = 1.0 / (1.0 + w * w)
        # d phi_b / dq = (d v cos_a - v sin_a d phi_a) / (1 + w^2), d v = (0, 1, 0, -1, 0) / h
        a = d_phi_a * MM_PER_M
        c = -v * sin_a * d_phi_a * d_phi_b * MM_PER_M
        b = cos_a / h * d_phi_b * MM_PER_M
        rows = []
        for p0, p1, p2, p3, p4 in (px, py, pz):
            turn = a * p2 + c * p3
            rows.append((p0 + turn, p1 + b * p3, -turn, -b * p3, p4))
        # The angle rows: theta_i = atan of the gimbals' offset over h.
        du = 1.0 / (h * (1.0 + u * u))
        dv = 1.0 / (h * (1.0 + v * v))
        rows.append((du, 0.0, -du, 0.0, 0.0))
        rows.append((0.0, dv, 0.0, -dv, 0.0))
        return np.array(rows)
