"""Controller parameters: what an operator may tune, with units and valid ranges."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from controller.bounds import Bounds

STRATEGIES = ("fixed", "adaptive", "airs")
AIRS_VARIANTS = ("stall", "literal")
HUMAN_CAUSED_MODES = ("paper", "rcm-shift")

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
    human_caused_mode: "paper" (Eq. 3, the displacement learned into kappa) or
        "rcm-shift" (the RCM point in use moves toward the force: controller.rcm_shift).
    rcm_shift_stiffness_mN_per_mm: the trocar's lateral stiffness the rcm-shift module
        starts from (its estimate then follows the measured one).
    rcm_shift_time_constant_s: how fast the rcm-shift module closes the gap to its
        target force (one step closes step / (this + step) of it).
    rcm_shift_max_speed_mm_s: the fastest the RCM point in use moves.
    rcm_shift_max_offset_mm: how far the RCM point in use may move in all from where it
        was placed.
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
    human_caused_mode: str = "paper"
    rcm_shift_stiffness_mN_per_mm: float = 2000.0
    rcm_shift_time_constant_s: float = 0.02
    rcm_shift_max_speed_mm_s: float = 10.0
    rcm_shift_max_offset_mm: float = 4.0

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


# Every parameter's unit, range and meaning, declared once: ControllerParams checks
# against it, and the API's body, the panel's sliders and the README's table are made
# from it. The ranges are wide bounds of sense (the scenario files and the paper's
# experiments sit well inside them).
PARAMS: dict[str, Bounds] = {
    "strategy": Bounds("fixed (software RCM, kappa = 0), adaptive (the paper's method), airs "
                       "(the velocity-scaling baseline, Eq. 26-27)",
                       choices=STRATEGIES),
    "rcm_depth_mm": Bounds("RCM in use, this far below gimbal A on the tool axis", "mm",
                           0.0, 100.0, open_low=True, open_high=True),
    "beta_mN": Bounds("force threshold: the robot-caused module learns above it", "mN",
                      0.0, 10_000.0, symbol="beta", slider=(0.0, 500.0), step=5.0),
    "c_mN": Bounds("margin: the human-caused module acts above beta + c when no "
                   "rotation is commanded", "mN", 0.0, 10_000.0,
                   symbol="c", slider=(0.0, 500.0), step=5.0),
    "l_r": Bounds("learning rate in the paper's units (stiffness merged in, Eq. 23); "
                  "one unit is lr_unit_mm_per_mN_rad2", "", 0.0, 100.0,
                  symbol="l_r", slider=(0.0, 5.0), step=0.1),
    "lr_unit_mm_per_mN_rad2": Bounds("the twin's value of one unit of l_r, set per "
                                     "tissue in the scenario", "mm / (mN rad^2)", 0.0, 1.0),
    "thetadot_max_rad_s": Bounds("the human-caused module's turning rate per axis (Eq. 3)",
                                 "rad/s", 0.0, 1.0, symbol="thetadot_max", slider=(0.0, 0.5),
                                 step=0.005),
    "airs_C": Bounds("AIRS deceleration proportion, 1 = 100 % (Eq. 27)", "", 0.0, 10.0,
                     symbol="C (1 = 100 %)", slider=(0.0, 2.0), step=0.05),
    "airs_variant": Bounds("stall (motion into force stops) or literal (Eq. 27 as printed)",
                           choices=AIRS_VARIANTS),
    "rotation_deadband_rad_s": Bounds("|thetadot_hat| above this counts as a rotation "
                                      "command", "rad/s", 0.0, 0.1),
    "max_kappa_step_mm_per_rad": Bounds("bound on the change of |kappa| per step; 0 = no "
                                        "bound", "mm/rad", 0.0, 1000.0),
    "human_caused_mode": Bounds("paper (Eq. 3, the eye's displacement learned into kappa) "
                                "or rcm-shift (the RCM point in use moves toward the "
                                "force; a deviation from the paper)",
                                choices=HUMAN_CAUSED_MODES),
    "rcm_shift_stiffness_mN_per_mm": Bounds("rcm-shift: the trocar's lateral stiffness "
                                            "to start from (then estimated)", "mN/mm",
                                            10.0, 100_000.0),
    "rcm_shift_time_constant_s": Bounds("rcm-shift: the admittance's time constant (a "
                                        "step closes step / (this + step) of the gap "
                                        "to the target force)", "s", 0.001, 10.0,
                                        symbol="rcm-shift time constant",
                                        slider=(0.005, 0.2), step=0.005),
    "rcm_shift_max_speed_mm_s": Bounds("rcm-shift: the RCM point's top speed", "mm/s",
                                       0.0, 20.0, open_low=True),
    "rcm_shift_max_offset_mm": Bounds("rcm-shift: how far the RCM point may move in all "
                                      "from where it was placed", "mm", 0.0, 10.0,
                                      open_low=True),
}


def validate_params(p: ControllerParams) -> None:
    """Raise ValueError with one line naming the first invalid value (PARAMS)."""
    for f in fields(p):
        PARAMS[f.name].check(f.name, getattr(p, f.name))
