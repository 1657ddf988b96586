"""Controller parameters: what an operator may tune, with units and valid ranges."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

STRATEGIES = ("fixed", "adaptive", "airs")
AIRS_VARIANTS = ("stall", "literal")

# The paper merges the unknown trocar stiffness lambda into l_r (Eq. 23). The twin needs
# l_r in physical units, mm / (mN rad^2); this is what one unit of the paper's l_r is
# worth. Chosen so that l_r = 1..4 sit in the low-gain regime where the paper's trends
# appear on the phantom (calibration in docs/assumptions.md).
# Scenario files set it per tissue, since the stiffness merged into it differs.
DEFAULT_LR_UNIT = 0.0002


@dataclass(frozen=True)
class ControllerParams:
    """Tunable parameters of the three strategies.

    strategy: "fixed" (kappa = 0), "adaptive" (the paper's method), "airs" (Eq. 26-27).
    rcm_depth_mm: where the RCM point in use is set: this far below the lower gimbal A
        on the tool axis, at the pose the run (or a change of this value) starts from;
        from then on it is a fixed point in the base frame.
    beta_mN, c_mN: force thresholds (robot-caused above beta, human-caused above beta + c).
    l_r: the paper's learning rate (dimensionless; stiffness merged in).
    lr_unit_mm_per_mN_rad2: the twin's value of one unit of l_r.
    thetadot_max_rad_s: the human-caused module's maximum angular rate per axis (Eq. 3).
    airs_C: AIRS deceleration proportion (1.0 = 100 %).
    airs_variant: "stall" (V_i = C |thetadot_i| sign(tau_i): at C = 100 % motion into a
        force above beta stops) or "literal" (V_i = 0.005 C sign(tau_i) rad/s, Eq. 27).
    rotation_deadband_rad_s: |thetadot_hat| above this counts as a rotation command.
    max_kappa_step_mm_per_rad: optional safeguard, an upper bound on the change of
        |kappa| (Frobenius) in one step; 0 disables it (the paper has none).
    """

    strategy: str = "adaptive"
    rcm_depth_mm: float = 15.0
    beta_mN: float = 100.0
    c_mN: float = 100.0
    l_r: float = 1.0
    lr_unit_mm_per_mN_rad2: float = DEFAULT_LR_UNIT
    thetadot_max_rad_s: float = 0.3
    airs_C: float = 1.0
    airs_variant: str = "stall"
    rotation_deadband_rad_s: float = 1e-6
    max_kappa_step_mm_per_rad: float = 0.0

    def __post_init__(self) -> None:
        validate_params(self)

    @property
    def learning_gain(self) -> float:
        """l_r in physical units, mm / (mN rad^2)."""
        return self.l_r * self.lr_unit_mm_per_mN_rad2

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def updated(self, **changes: Any) -> ControllerParams:
        """A copy with changes applied; raises ValueError naming a bad key or value."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown controller parameter: {unknown[0]}")
        return replace(self, **changes)


_NON_NEGATIVE = ("beta_mN", "c_mN", "l_r", "lr_unit_mm_per_mN_rad2", "thetadot_max_rad_s",
                 "airs_C", "rotation_deadband_rad_s", "max_kappa_step_mm_per_rad")


def validate_params(p: ControllerParams) -> None:
    """Raise ValueError with one line naming the first invalid value."""
    if p.strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {p.strategy!r}; choose one of {', '.join(STRATEGIES)}")
    if p.airs_variant not in AIRS_VARIANTS:
        raise ValueError(f"unknown airs_variant {p.airs_variant!r}; choose one of "
                         f"{', '.join(AIRS_VARIANTS)}")
    for name in (*_NON_NEGATIVE, "rcm_depth_mm"):
        value = getattr(p, name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    for name in _NON_NEGATIVE:
        if getattr(p, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(p, name)!r}")
    if not 0 < p.rcm_depth_mm < 100:
        raise ValueError(f"rcm_depth_mm must be in (0, 100), got {p.rcm_depth_mm!r}")
