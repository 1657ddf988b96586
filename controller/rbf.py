"""The RBF approximator kappa(q) of the paper (Eq. 12, 24, 25).

kappa(q) = W S(q) + b is a 5x2 matrix (mm/rad) added to the two angle columns of the
inverse RCM Jacobian. S_k(q) = exp(-||q - delta_k||^2 / sigma^2) with centres delta_k on
a p^5 grid over the joint ranges (Eq. 24). q is in mm, the unit of the paper's centres
and bandwidth.

Because the centres form a full grid, S(q) factorises: exp(-sum_j (q_j - c_j)^2 / s^2)
is the outer product over joints of 1-D Gaussians. We compute it that way (5 x p
exponentials instead of p^5); the result is the same number. For five joints on equal
axes, S(q) and kappa itself are computed in `controller.kernels`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller import kernels


def grid_axes(lower_mm: np.ndarray, upper_mm: np.ndarray, p: int) -> list[np.ndarray]:
    """Per-joint centre coordinates of Eq. 24: p evenly spaced values from min to max."""
    if p < 2:
        raise ValueError(f"rbf p must be at least 2, got {p}")
    return [np.linspace(lo, hi, p) for lo, hi in zip(lower_mm, upper_mm, strict=True)]


def bandwidth_eq25(lower_mm: np.ndarray, upper_mm: np.ndarray, p: int) -> float:
    """sigma of Eq. 25 with n = number of joints (10.7 mm for five +-12 mm joints, p = 5).

    The paper reports 15.2 mm, which Eq. 25 gives only with n = 10; the default
    configuration uses the paper's 15.2 (see RbfConfig).
    """
    return float(np.sqrt(np.sum(((upper_mm - lower_mm) / p) ** 2)))


@dataclass(frozen=True)
class RbfApproximator:
    """Gaussian RBF features on a full grid of centres.

    axes_mm: one array of p centre coordinates per joint (mm).
    sigma_mm: shared bandwidth (mm).
    """

    axes_mm: tuple[np.ndarray, ...]
    sigma_mm: float
    _stacked_axes: np.ndarray | None = field(init=False, repr=False, compare=False)
    five_joint_grid: tuple[np.ndarray, float] | None = field(init=False, repr=False,
                                                             compare=False)
    """(axes (5, p), -1 / sigma^2) for five joints on equal axes (controller.kernels's
    arguments), else None."""

    def __post_init__(self) -> None:
        same_size = len({len(a) for a in self.axes_mm}) == 1
        stacked = np.stack(self.axes_mm) if same_size else None
        for array in (*self.axes_mm, stacked):
            if array is not None:
                array.flags.writeable = False  # frozen, and shared (approximator_for)
        object.__setattr__(self, "_stacked_axes", stacked)
        five = stacked is not None and len(stacked) == 5
        object.__setattr__(self, "five_joint_grid",
                           (stacked, -1.0 / self.sigma_mm**2) if five else None)

    @classmethod
    def on_grid(cls, lower_mm: np.ndarray, upper_mm: np.ndarray, p: int,
                sigma_mm: float) -> RbfApproximator:
        if not sigma_mm > 0:
            raise ValueError(f"rbf sigma must be positive, got {sigma_mm}")
        return cls(tuple(grid_axes(lower_mm, upper_mm, p)), float(sigma_mm))

    @property
    def n_centres(self) -> int:
        """k, the number of neurons (p^5 for the paper's grid)."""
        return math.prod(len(a) for a in self.axes_mm)

    def centres(self) -> np.ndarray:
        """All centres delta_k, shape (k, 5), in the order features() uses."""
        mesh = np.meshgrid(*self.axes_mm, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def features(self, q_mm: np.ndarray) -> np.ndarray:
        """S(q), shape (k,)."""
        if self.five_joint_grid is not None:  # the HPSM's five joints (the paper's case)
            return kernels.features(q_mm, *self.five_joint_grid)
        if self._stacked_axes is not None:
            # Equal-size axes: one exp over all of them.
            distance = q_mm[:, None] - self._stacked_axes
            factors = np.exp(distance * distance * (-1.0 / self.sigma_mm**2))
        else:
            factors = [np.exp(-((qj - axis) ** 2) / self.sigma_mm**2)
                       for axis, qj in zip(self.axes_mm, q_mm, strict=True)]
        return _outer_all(list(factors))


def _outer_all(factors: list[np.ndarray]) -> np.ndarray:
    """Flattened outer product of 1-D arrays, first factor slowest (C order).

    Built from the last factor up, so each product has a long inner loop (numpy's
    per-row overhead dominates short ones); the last one makes the full-size array.
    """
    product = factors[-1]
    for factor in reversed(factors[:-1]):
        product = np.multiply.outer(factor, product).ravel()
    return product

