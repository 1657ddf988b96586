"""The weight and bias update of Eq. 21-23.

Delta W_ij = l_r * step * tau^T R J_(1:3, j) S(q) thetadot_i
Delta b_ij = l_r * step * tau^T R J_(1:3, j) thetadot_i

`update_direction` is their common factor, `weight_bias_update` the two updates.
Units: tau in mN, J in mm/mm, thetadot in rad/s, step in s; the gain in mm / (mN rad^2),
so that kappa is in mm/rad. Why and how: docs/modules.md.
"""

from __future__ import annotations

import numpy as np


def update_direction(tau_xyz_mN: np.ndarray, jac_translation: np.ndarray,
                     thetadot_rad_s: np.ndarray) -> np.ndarray:
    """G_ji = (tau_xyz^T J_t)_j thetadot_i, shape (5, 2): the common factor of Eq. 23."""
    return np.multiply.outer(tau_xyz_mN @ jac_translation, thetadot_rad_s)


def weight_bias_update(tau_xyz_mN: np.ndarray, jac_translation: np.ndarray,
                       features: np.ndarray, thetadot_rad_s: np.ndarray, step_s: float,
                       gain_mm_per_mN_rad2: float) -> tuple[np.ndarray, np.ndarray]:
    """(Delta W (5, 2, k), Delta b (5, 2)) of Eq. 23.

    gain_mm_per_mN_rad2 is the paper's l_r times the twin's unit scale
    (ControllerParams.learning_gain).
    """
    # The scale goes on the two rates rather than on the (5, 2) product: one array
    # operation fewer per step.
    common = update_direction(tau_xyz_mN, jac_translation,
                              (gain_mm_per_mN_rad2 * step_s) * thetadot_rad_s)
    return np.multiply.outer(common, features), common
