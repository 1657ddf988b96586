"""The 3D force sensor on the tool holder: tau_abc = R tau_xyz + noise, quantised."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.forces import base_to_sensor_floats


@dataclass(frozen=True)
class SensorParams:
    """noise_mN: standard deviation of white Gaussian noise per axis.
    resolution_mN: quantisation step (10 mN for the paper's ATI K3D40; 0 = none).
    """

    noise_mN: float = 2.0
    resolution_mN: float = 10.0


def read_sensor(sensor: SensorParams, tau_xyz_mN: np.ndarray, theta_rad: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """The sensor-frame reading tau_abc (mN) for the true base-frame force."""
    return np.array(read_sensor_floats(sensor, np.asarray(tau_xyz_mN, dtype=float).tolist(),
                                       np.asarray(theta_rad, dtype=float).tolist(), rng))


def read_sensor_floats(sensor: SensorParams, tau_xyz_mN: Sequence[float],
                       theta_rad: Sequence[float], rng: np.random.Generator) -> list[float]:
    """read_sensor on Python floats (cheaper than numpy calls for three axes)."""
    # round(x, 0) rounds half to even and keeps nan and inf, as np.round does.
    noise = sensor.noise_mN
    a, b, c = base_to_sensor_floats(tau_xyz_mN, theta_rad)
    noise_a, noise_b, noise_c = rng.standard_normal(3).tolist()
    a, b, c = a + noise * noise_a, b + noise * noise_b, c + noise * noise_c
    resolution = sensor.resolution_mN
    if resolution > 0.0:
        return [round(a / resolution, 0) * resolution, round(b / resolution, 0) * resolution,
                round(c / resolution, 0) * resolution]
    return [a, b, c]
