"""The weight and bias update of Eq. 21-23.

Delta W_ij = l_r * step * tau^T R J_(1:3, j) S(q) thetadot_i
Delta b_ij = l_r * step * tau^T R J_(1:3, j) thetadot_i

`update_direction` is their common factor, `weight_bias_update` the two updates.
Units: tau in mN, J in mm/mm, thetadot in rad/s, step in s; the gain in mm / (mN rad^2),
so that kappa is in mm/rad. Why and how: docs/modules.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def update_direction(tau_xyz_mN: Sequence[float],
                     jac_translation: Sequence[Sequence[float]],
                     thetadot_rad_s: Sequence[float]) -> list[tuple[float, float]]:
    """G_ji = (tau_xyz^T J_t)_j thetadot_i: five rows j of two i, as Python floats.

    jac_translation: the three translation rows of J. The sums run left to right, as
    numpy's product of a 3-vector and a 3x5 matrix does (the same numbers).
    """
    tx, ty, tz = tau_xyz_mN
    rate_1, rate_2 = thetadot_rad_s
    rows = []
    for a, b, c in zip(*jac_translation, strict=True):
        projected = tx * a + ty * b + tz * c
        rows.append((projected * rate_1, projected * rate_2))
    return rows


def weight_bias_update(tau_xyz_mN: Sequence[float], jac_translation: Sequence[Sequence[float]],
                       features: np.ndarray, thetadot_rad_s: Sequence[float], step_s: float,
                       gain_mm_per_mN_rad2: float) -> tuple[np.ndarray, np.ndarray]:
    """(Delta W (5, 2, k), Delta b (5, 2)) of Eq. 23.

    gain_mm_per_mN_rad2 is the paper's l_r times the twin's unit scale
    (ControllerParams.learning_gain).
    """
    # The scale goes on the two rates rather than on the (5, 2) product: two products
    # fewer per step.
    scale = gain_mm_per_mN_rad2 * step_s
    rate_1, rate_2 = thetadot_rad_s
    common = np.array(update_direction(tau_xyz_mN, jac_translation,
                                       (scale * rate_1, scale * rate_2)))
    return np.multiply.outer(common, features), common
