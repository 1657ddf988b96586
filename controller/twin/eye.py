"""Quasi-static eye and trocar model (DESIGN.md section 4; an assumption).

The eye is a rigid sphere that rotates about its centre. The trocar is a short
cannula on the sclera whose centre moves with the eye. The force on the tool is a
spring on the part of the tool-axis-to-trocar-centre distance beyond the cannula's
clearance (stiffness k_contact), in series with the eye's own rotational compliance
(tangential stiffness k_eye = K_rot / r^2 at the trocar):

    |F| = k_series * max(d - clearance, 0),   k_series = k_contact k_eye / (k_contact + k_eye)

directed from the axis toward the trocar centre (the trocar pushes the tool back). The
eye yields by |F| / k_eye at the trocar. Beyond a breakaway force the eye slips
(perfectly plastic: its rest orientation moves so that |F| stays at the breakaway force;
the phantom's servo holder, or the ex-vivo eye's tissue, gives way). An optional creep
lets a soft eye drift slowly toward where it is pushed. Axial friction is ignored, as in
the paper. Frames: base frame, mm, mN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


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
    """

    radius_mm: float = 12.0
    trocar_mm: tuple[float, float, float] = (0.0, 0.0, -16.0)
    clearance_mm: float = 0.01
    contact_stiffness_mN_per_mm: float = 20000.0
    rotational_stiffness_mNmm_per_rad: float = 338000.0
    slip_force_mN: float = 0.0
    creep_per_s: float = 0.0
    damping_mNs_per_mm: float = 0.0

    @property
    def centre_mm(self) -> np.ndarray:
        return np.asarray(self.trocar_mm) - np.array([0.0, 0.0, self.radius_mm])

    @property
    def eye_stiffness_mN_per_mm(self) -> float:
        """Tangential stiffness of the eye at the trocar, K_rot / r^2."""
        return self.rotational_stiffness_mNmm_per_rad / self.radius_mm**2

    @property
    def series_stiffness_mN_per_mm(self) -> float:
        kc, ke = self.contact_stiffness_mN_per_mm, self.eye_stiffness_mN_per_mm
        return kc * ke / (kc + ke)


@dataclass(frozen=True)
class EyeState:
    """Orientation of the eye, as rotation vectors (rad) about its centre.

    disturbance_rotvec: the commanded rest rotation (the surgeon turning the eye).
    slip_rotvec: rotation accumulated by slip and creep.
    """

    disturbance_rotvec: np.ndarray
    slip_rotvec: np.ndarray
    excess_mm: float = 0.0

    @classmethod
    def rest(cls) -> EyeState:
        return cls(np.zeros(3), np.zeros(3), 0.0)

    def rest_rotation(self) -> np.ndarray:
        return pin.exp3(self.slip_rotvec) @ pin.exp3(self.disturbance_rotvec)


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


def _lateral(vector: np.ndarray, axis: np.ndarray) -> np.ndarray:
    return vector - float(vector @ axis) * axis


def _rotvec_moving_point(radius_vec: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """Small rotation about the centre that moves the point at radius_vec by displacement."""
    return np.cross(radius_vec, displacement) / float(radius_vec @ radius_vec)


def solve_contact(eye: EyeParams, state: EyeState, gimbal_a_mm: np.ndarray,
                  axis: np.ndarray, step_s: float) -> Contact:
    """Force on the tool for the tool axis line (A, t) and the eye in its current state."""
    centre = eye.centre_mm
    rest_rotation = state.rest_rotation()
    trocar_rest = centre + rest_rotation @ (np.asarray(eye.trocar_mm) - centre)
    offset = _lateral(trocar_rest - gimbal_a_mm, axis)
    distance = float(np.linalg.norm(offset))
    excess = distance - eye.clearance_mm
    if excess <= 0.0:
        return Contact(np.zeros(3), trocar_rest, distance, rest_rotation,
                       EyeState(state.disturbance_rotvec, state.slip_rotvec, 0.0))

    direction = offset / distance
    k_series = eye.series_stiffness_mN_per_mm
    excess_rate = (excess - state.excess_mm) / step_s
    force_norm = max(k_series * excess + eye.damping_mNs_per_mm * excess_rate, 0.0)
    slip_rotvec = state.slip_rotvec
    radius_vec = trocar_rest - centre
    if eye.slip_force_mN > 0.0 and force_norm > eye.slip_force_mN:
        slide = -(force_norm - eye.slip_force_mN) / k_series * direction
        slip_rotvec = slip_rotvec + _rotvec_moving_point(radius_vec, slide)
        trocar_rest = trocar_rest + slide
        force_norm = eye.slip_force_mN
    force = force_norm * direction
    yield_mm = -force / eye.eye_stiffness_mN_per_mm
    if eye.creep_per_s > 0.0:
        slip_rotvec = slip_rotvec + _rotvec_moving_point(
            radius_vec, eye.creep_per_s * step_s * yield_mm)
    trocar = trocar_rest + yield_mm
    eye_rotation = pin.exp3(_rotvec_moving_point(radius_vec, trocar - trocar_rest)) @ (
        pin.exp3(slip_rotvec) @ pin.exp3(state.disturbance_rotvec))
    offset_after = float(np.linalg.norm(_lateral(trocar - gimbal_a_mm, axis)))
    return Contact(force, trocar, offset_after, eye_rotation,
                   EyeState(state.disturbance_rotvec, slip_rotvec, excess))
