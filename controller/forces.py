"""Force conventions, Eq. 1-2 (sensor to base frame) and Eq. 3 (human-caused rates).

Convention used everywhere in this project: tau is the force the trocar exerts on the
tool, in mN, as the sensor on the tool holder reads it. When the tool axis sits off the
trocar centre, the trocar pushes the tool back toward its centre. With this sign,
the paper's update law (Eq. 21-23) as printed is gradient *descent* on
g = |tau|^2 / 2, and Eq. 3 and Eq. 27 act in the directions the paper describes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def sensor_rotation(theta_rad: np.ndarray) -> np.ndarray:
    """R(theta1, theta2) of Eq. 2 (R = Ry(theta1) Rx(theta2)); tau_abc = R tau_xyz."""
    c1, s1 = np.cos(theta_rad[0]), np.sin(theta_rad[0])
    c2, s2 = np.cos(theta_rad[1]), np.sin(theta_rad[1])
    return np.array([
        [c1, s1 * s2, s1 * c2],
        [0.0, c2, -s2],
        [-s1, s2 * c1, c1 * c2],
    ])


def sensor_to_base(tau_abc_mN: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Eq. 1: tau_xyz = R^-1 tau_abc (R is a rotation, so R^-1 = R^T).

    Written out, since it runs every control step (the matrix form is sensor_rotation).
    """
    return np.array(sensor_to_base_floats(np.asarray(tau_abc_mN, dtype=float).tolist(),
                                          np.asarray(theta_rad, dtype=float).tolist()))


def sensor_to_base_floats(tau_abc_mN: Sequence[float],
                          theta_rad: Sequence[float]) -> tuple[float, float, float]:
    """sensor_to_base on Python floats (for three elements, scalar maths is cheaper than
    numpy's)."""
    theta1, theta2 = theta_rad
    c1, s1 = math.cos(theta1), math.sin(theta1)
    c2, s2 = math.cos(theta2), math.sin(theta2)
    a, b, c = tau_abc_mN
    return (c1 * a - s1 * c,
            s1 * s2 * a + c2 * b + c1 * s2 * c,
            s1 * c2 * a - s2 * b + c1 * c2 * c)


def base_to_sensor(tau_xyz_mN: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Inverse of Eq. 1, used by the twin's sensor model (R tau_xyz written out)."""
    return np.array(base_to_sensor_floats(np.asarray(tau_xyz_mN, dtype=float).tolist(),
                                          np.asarray(theta_rad, dtype=float).tolist()))


def base_to_sensor_floats(tau_xyz_mN: Sequence[float],
                          theta_rad: Sequence[float]) -> tuple[float, float, float]:
    """base_to_sensor on Python floats."""
    theta1, theta2 = theta_rad
    c1, s1 = math.cos(theta1), math.sin(theta1)
    c2, s2 = math.cos(theta2), math.sin(theta2)
    x, y, z = tau_xyz_mN
    return (c1 * x + s1 * s2 * y + s1 * c2 * z,
            c2 * y - s2 * z,
            -s1 * x + s2 * c1 * y + c1 * c2 * z)


def human_caused_rates(tau_xyz_mN: np.ndarray, thetadot_max_rad_s: float) -> np.ndarray:
    """Eq. 3: angular rates (rad/s) toward the lateral force, at most thetadot_max.

    Rotating theta1 positive moves the part of the tool below the RCM point toward +x,
    so sign(tau_x) moves the tool at the trocar toward the trocar centre (for a trocar
    below the RCM point, as in the paper's set-up).
    """
    # On Python floats (the same IEEE operations as numpy's on the array's elements).
    tx, ty, tz = np.asarray(tau_xyz_mN, dtype=float).tolist()
    norm = math.sqrt(tx * tx + ty * ty + tz * tz)
    if norm == 0.0:
        return np.zeros(2)
    return np.array([
        _sign(tx) * thetadot_max_rad_s * math.sqrt(tx * tx + tz * tz) / norm,
        _sign(ty) * thetadot_max_rad_s * math.sqrt(ty * ty + tz * tz) / norm,
    ])


def _sign(value: float) -> float:
    """np.sign on a float: -1, 0 or 1 (0.0 for -0.0), nan for nan."""
    if value > 0.0:
        return 1.0
    if value < 0.0:
        return -1.0
    return 0.0 if value == 0.0 else value
