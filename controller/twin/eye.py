"""Quasi-static eye and trocar model (an assumption: docs/assumptions.md).

The eye (`EyeParams`, `EyeState`) is a rigid sphere that rotates about its centre; the
trocar, a short cannula on the sclera, moves with it. `solve_contact` gives the `Contact`:
the force on the tool (base frame, mm, mN), from the axis toward the trocar centre,

    |F| = k_series * max(d - clearance, 0),   k_series = k_contact k_eye / (k_contact + k_eye)

until the eye slips at a breakaway force (creep, damping optional). Why and how: docs/modules.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pinocchio as pin

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class EyeParams:
    """Physical constants of the eye and trocar.

    radius_mm: eye radius.
    trocar_mm: trocar centre at rest (base frame); the eye centre lies radius_mm below it.
    clearance_mm: radial play between the needle and the cannula.
    contact_stiffness_mN_per_mm: stiffness of the cannula wall on the needle.
    rotational_stiffness_mNmm_per_rad: K_rot of the eye's holder or orbit.
    slip_force_mN: breakaway force above which the eye slips; 0 disables slip.
    creep_per_s: rate at which the rest orientation follows the yielded one; 0 disables.
    rotational_damping_mNmms_per_rad: D_rot, viscous damping of the eye's yield about its
        centre (the servo's PD holding the phantom, viscoelastic tissue); 0 = none.
    """

    radius_mm: float = 12.0
    trocar_mm: tuple[float, float, float] = (0.0, 0.0, -16.0)
    clearance_mm: float = 0.01
    contact_stiffness_mN_per_mm: float = 20000.0
    rotational_stiffness_mNmm_per_rad: float = 338000.0
    slip_force_mN: float = 0.0
    creep_per_s: float = 0.0
    rotational_damping_mNmms_per_rad: float = 0.0

    @property
    def centre_mm(self) -> np.ndarray:
        return np.asarray(self.trocar_mm) - np.array([0.0, 0.0, self.radius_mm])

    @cached_property
    def _rest_geometry(self) -> tuple[Vec3, Vec3]:
        """(the centre, the trocar's rest offset from it) as Python floats, which
        solve_contact needs every step; the parameters are frozen, so computed once
        (the same operations as centre_mm)."""
        centre = self.centre_mm
        radius = np.asarray(self.trocar_mm) - centre
        return tuple(centre.tolist()), tuple(radius.tolist())  # type: ignore[return-value]

    @cached_property
    def _stiffness(self) -> tuple[float, float, float]:
        """(k_contact, k_eye, d_eye): the properties below, computed once."""
        return (self.contact_stiffness_mN_per_mm, self.eye_stiffness_mN_per_mm,
                self.eye_damping_mNs_per_mm)

    @property
    def eye_stiffness_mN_per_mm(self) -> float:
        """Tangential stiffness of the eye at the trocar, K_rot / r^2."""
        return self.rotational_stiffness_mNmm_per_rad / self.radius_mm**2

    @property
    def eye_damping_mNs_per_mm(self) -> float:
        """Tangential damping of the eye at the trocar, D_rot / r^2."""
        return self.rotational_damping_mNmms_per_rad / self.radius_mm**2

    @property
    def series_stiffness_mN_per_mm(self) -> float:
        kc, ke = self.contact_stiffness_mN_per_mm, self.eye_stiffness_mN_per_mm
        return kc * ke / (kc + ke)


@dataclass(frozen=True)
class EyeState:
    """Orientation of the eye, as rotation vectors (rad) about its centre.

    disturbance_rotvec: the commanded rest rotation (the surgeon turning the eye).
    slip_rotvec: rotation accumulated by slip and creep.
    yield_mm: the elastic yield of the trocar from its rest position (base frame).
    """

    disturbance_rotvec: np.ndarray
    slip_rotvec: np.ndarray
    yield_mm: np.ndarray

    @classmethod
    def rest(cls) -> EyeState:
        return cls(np.zeros(3), np.zeros(3), np.zeros(3))


@dataclass(frozen=True)
class Contact:
    """The result of one quasi-static solve.

    force_mN: force of the trocar on the tool (base frame) = tau_xyz.
    trocar_mm: the trocar centre after the eye yielded.
    offset_mm: lateral distance from the tool axis to the trocar centre (RCM error).
    eye_rotation: orientation of the eye (3x3) including the elastic yield.
    state: the eye state after slip and creep.
    """

    force_mN: np.ndarray
    trocar_mm: np.ndarray
    offset_mm: float
    eye_rotation: np.ndarray
    state: EyeState


def _key(rotvec: np.ndarray) -> bytes:
    """A rotation vector's float64 bytes: the caches' key (it tells -0.0 from 0.0)."""
    return np.asarray(rotvec, dtype=float).tobytes()


# The eye keeps one orientation for most steps: its rotations are kept for the last
# orientations asked. A step that slips asks for the rotation after the slip first, then
# (the next step) for the offset after it.
@functools.lru_cache(maxsize=64)
def _exp3(rotvec: bytes) -> np.ndarray:
    rotation = pin.exp3(np.frombuffer(rotvec))
    rotation.flags.writeable = False
    return rotation


@functools.lru_cache(maxsize=64)
def _rest_rotation(slip_rotvec: bytes, disturbance_rotvec: bytes) -> np.ndarray:
    """The eye's rest rotation exp(slip) exp(disturbance), read-only."""
    rotation = _exp3(slip_rotvec) @ _exp3(disturbance_rotvec)
    rotation.flags.writeable = False
    return rotation


@functools.lru_cache(maxsize=64)
def _rest_offset(slip_rotvec: bytes, disturbance_rotvec: bytes, rest_radius: Vec3) -> Vec3:
    """The trocar's offset from the centre after the rest rotation, as Python floats."""
    rotation = _rest_rotation(slip_rotvec, disturbance_rotvec)
    return tuple((rotation @ np.array(rest_radius)).tolist())  # type: ignore[return-value]


def _lateral(vector: Sequence[float], axis: Sequence[float]) -> Vec3:
    """The part of vector normal to the unit axis."""
    (vx, vy, vz), (tx, ty, tz) = vector, axis
    along = vx * tx + vy * ty + vz * tz
    return vx - along * tx, vy - along * ty, vz - along * tz


def _rotvec_moving_point(radius_vec: Vec3, displacement: Vec3) -> Vec3:
    """Small rotation about the centre that moves the point at radius_vec by displacement."""
    (rx, ry, rz), (dx, dy, dz) = radius_vec, displacement
    r_sq = rx * rx + ry * ry + rz * rz
    return (ry * dz - rz * dy) / r_sq, (rz * dx - rx * dz) / r_sq, (rx * dy - ry * dx) / r_sq


def solve_contact(eye: EyeParams, state: EyeState, gimbal_a_mm: np.ndarray,
                  axis: np.ndarray, step_s: float) -> Contact:
    """Force on the tool for the tool axis line (A, t) and the eye in its current state.

    o is the lateral offset from the axis to the trocar at rest, y the eye's yield at the
    trocar and z = o + y the offset after it. The eye obeys d_eye dy/dt + k_eye y = -F;
    implicit Euler over the step, with D = d_eye / step_s, gives
    (D + k_eye) z + k_contact max(|z| - clearance, 0) z / |z| = (D + k_eye) o + D y_prev,
    so z is parallel to the right-hand side r and |z| solves a scalar piecewise-linear
    equation. D = 0 is the quasi-static series spring of the module docstring.
    """
    return solve_contact_floats(eye, state, np.asarray(gimbal_a_mm, dtype=float).tolist(),
                                np.asarray(axis, dtype=float).tolist(), step_s)


def solve_contact_floats(eye: EyeParams, state: EyeState, gimbal_a_mm: Sequence[float],
                         axis: Sequence[float], step_s: float) -> Contact:
    """solve_contact for A and t given as Python floats."""
    # The 3-vectors are Python floats here: this runs every twin step, and for three
    # elements scalar maths is several times cheaper than numpy calls.
    t = axis
    ax, ay, az = gimbal_a_mm
    (cx, cy, cz), rest_radius = eye._rest_geometry
    slip_key, disturbance_key = _key(state.slip_rotvec), _key(state.disturbance_rotvec)
    rest_rotation = _rest_rotation(slip_key, disturbance_key)
    rx, ry, rz = radius_vec = _rest_offset(slip_key, disturbance_key, rest_radius)
    rest_x, rest_y, rest_z = cx + rx, cy + ry, cz + rz
    ox, oy, oz = _lateral((rest_x - ax, rest_y - ay, rest_z - az), t)
    k_contact, k_eye, eye_damping = eye._stiffness
    damping = eye_damping / step_s
    spring = damping + k_eye
    px, py, pz = _lateral(state.yield_mm.tolist(), t)
    hx, hy, hz = spring * ox + damping * px, spring * oy + damping * py, spring * oz + damping * pz
    rhs_norm = math.sqrt(hx * hx + hy * hy + hz * hz)
    slip_rotvec = state.slip_rotvec

    if rhs_norm <= spring * eye.clearance_mm:
        # No contact: a damped eye relaxes toward rest, an undamped one is at rest.
        yield_mm = (hx / spring - ox, hy / spring - oy, hz / spring - oz)
        force_norm, (ux, uy, uz) = 0.0, (0.0, 0.0, 0.0)
    else:
        ux, uy, uz = hx / rhs_norm, hy / rhs_norm, hz / rhs_norm
        total = spring + k_contact
        force_norm = k_contact * (rhs_norm - spring * eye.clearance_mm) / total
        if eye.slip_force_mN > 0.0 and force_norm > eye.slip_force_mN:
            # dF/d|o| = k_contact (D + k_eye) / total: the slide that brings F to breakaway.
            slide_norm = -(force_norm - eye.slip_force_mN) * total / (k_contact * spring)
            slide = (slide_norm * ux, slide_norm * uy, slide_norm * uz)
            slip_rotvec = slip_rotvec + np.array(_rotvec_moving_point(radius_vec, slide))
            rest_x, rest_y, rest_z = rest_x + slide[0], rest_y + slide[1], rest_z + slide[2]
            ox, oy, oz = ox + slide[0], oy + slide[1], oz + slide[2]
            force_norm = eye.slip_force_mN
        reach = eye.clearance_mm + force_norm / k_contact
        yield_mm = (reach * ux - ox, reach * uy - oy, reach * uz - oz)
        if eye.creep_per_s > 0.0:
            creep = eye.creep_per_s * step_s
            slip_rotvec = slip_rotvec + np.array(_rotvec_moving_point(
                radius_vec, (creep * yield_mm[0], creep * yield_mm[1], creep * yield_mm[2])))

    trocar = (rest_x + yield_mm[0], rest_y + yield_mm[1], rest_z + yield_mm[2])
    if slip_rotvec is not state.slip_rotvec:
        # Slip or creep moved the rest orientation during this step.
        rest_rotation = _rest_rotation(_key(slip_rotvec), disturbance_key)
    eye_rotation = pin.exp3(np.array(_rotvec_moving_point(radius_vec, yield_mm))) @ rest_rotation
    lx, ly, lz = _lateral((trocar[0] - ax, trocar[1] - ay, trocar[2] - az), t)
    offset_after = math.sqrt(lx * lx + ly * ly + lz * lz)
    force = np.array([force_norm * ux, force_norm * uy, force_norm * uz])
    return Contact(force, np.array(trocar), offset_after, eye_rotation,
                   EyeState(state.disturbance_rotvec, slip_rotvec, np.array(yield_mm)))
