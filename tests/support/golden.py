"""The golden runs: headless twin runs whose every step is recorded once and checked
against later code (tests/test_controller/test_golden.py).

`trace` runs one of RUNS as `controller.simulation.run_scenario` does and returns, per
quantity, every step's values as one float64 array (None, as in a pivot without
rotation, becomes nan). `record` writes the golden file: a SHA-256 digest of each
quantity's bytes over all steps, and the values of the STRIDED ones at every STRIDE-th
step and the last (enough to say where and by how much a run left the golden, in a small file).

Regenerate (only when a change of the numbers is intended, and say so in the commit):
    PYTHONPATH=.:tests python -m support.golden
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.scenario import load_scenario
from controller.simulation import Sample, Simulation, run_to_end
from controller.step import MODULES

GOLDEN_PATH = Path(__file__).resolve().parent.parent / "test_controller" / "golden_runs.npz"
STRIDE = 10


@dataclass(frozen=True)
class GoldenRun:
    """One headless run: a built-in scenario, a strategy and overrides."""

    name: str
    scenario: str
    strategy: str
    overrides: tuple[str, ...] = ()


MS, SWEEP, PORCINE = "phantom-master-slave", "phantom-sweep", "porcine-sweep"
RCM_SHIFT = 'controller.human_caused_mode="rcm-shift"'
TEN_MS = "run.step_s=0.01"

RUNS = (
    GoldenRun("ms-fixed-100ms", MS, "fixed"),
    GoldenRun("ms-adaptive-100ms", MS, "adaptive"),
    GoldenRun("ms-airs-100ms", MS, "airs"),
    GoldenRun("ms-airs-literal-100ms", MS, "airs", ('controller.airs_variant="literal"',)),
    GoldenRun("ms-rcm-shift-100ms", MS, "adaptive", (RCM_SHIFT,)),
    # The quasi-static eye (no damping) and the update's bound on |Delta kappa|.
    GoldenRun("ms-adaptive-undamped-bounded-100ms", MS, "adaptive",
              ("eye.rotational_damping_mNmms_per_rad=0.0",
               "controller.max_kappa_step_mm_per_rad=0.002")),
    GoldenRun("ms-fixed-10ms", MS, "fixed", (TEN_MS,)),
    GoldenRun("ms-adaptive-10ms", MS, "adaptive", (TEN_MS,)),
    GoldenRun("ms-airs-10ms", MS, "airs", (TEN_MS,)),
    GoldenRun("ms-rcm-shift-10ms", MS, "adaptive", (TEN_MS, RCM_SHIFT)),
    # Sweeps to the joint bounds (blocked steps), slip and creep (porcine), a joint lag.
    GoldenRun("sweep-adaptive-100ms", SWEEP, "adaptive"),
    GoldenRun("sweep-rcm-shift-100ms", SWEEP, "adaptive", (RCM_SHIFT,)),
    GoldenRun("porcine-adaptive-100ms", PORCINE, "adaptive"),
    GoldenRun("porcine-rcm-shift-lag-100ms", PORCINE, "adaptive",
              (RCM_SHIFT, "robot.joint_lag_s=0.15")),
)

# Per-step quantities, from each Sample (vectors flattened; booleans and the module's
# index in controller.step.MODULES as floats).
QUANTITIES = ("t_s", "q_mm", "qdot_cmd_mm_s", "tau_abc_mN", "tau_xyz_mN", "tau_norm_mN",
              "true_force_mN", "theta_rad", "theta_rate_rad_s", "kappa_norm",
              "rcm_point_mm", "pivot_mm", "trocar_mm", "tip_mm", "gimbal_a_mm", "tool_axis",
              "rcm_error_mm", "eye_rotation", "module", "learning", "at_limit")
# Those whose values are kept at every STRIDE-th step too (the rest, the scene's
# geometry, follow from q and the contact).
STRIDED = ("q_mm", "qdot_cmd_mm_s", "tau_abc_mN", "tau_xyz_mN", "tau_norm_mN",
           "true_force_mN", "theta_rad", "theta_rate_rad_s", "kappa_norm", "rcm_point_mm",
           "trocar_mm", "rcm_error_mm", "module", "learning", "at_limit")
# And the learning state after the last step.
FINAL = ("weights", "bias")


def _row(sample: Sample, name: str, width: int) -> np.ndarray:
    if name == "module":
        return np.array([float(MODULES.index(sample.module))])
    value = getattr(sample, name)
    if value is None:
        return np.full(width, np.nan)
    return np.asarray(value, dtype=float).ravel()


_WIDTHS = {"pivot_mm": 3}


def trace(run: GoldenRun) -> dict[str, np.ndarray]:
    """Every quantity of every step of `run` (rows: steps), and the final W and b."""
    scenario = load_scenario(run.scenario, list(run.overrides))
    sim = Simulation.from_scenario(scenario, run.strategy)
    samples = run_to_end(sim)
    values = {name: np.stack([_row(s, name, _WIDTHS.get(name, 0)) for s in samples])
              for name in QUANTITIES}
    values["weights"] = sim.learning.weights
    values["bias"] = sim.learning.bias
    return values


def digest(values: np.ndarray) -> str:
    """SHA-256 of the array's float64 bytes (C order) and its shape."""
    array = np.ascontiguousarray(values, dtype=np.float64)
    return hashlib.sha256(repr(array.shape).encode() + array.tobytes()).hexdigest()


def strided(values: np.ndarray) -> np.ndarray:
    """The rows recorded in full: every STRIDE-th step and the last."""
    rows = sorted({*range(0, len(values), STRIDE), len(values) - 1})
    return values[rows]


def record(path: Path = GOLDEN_PATH) -> None:
    """Write the golden file for RUNS as the code is now."""
    arrays: dict[str, np.ndarray] = {}
    for run in RUNS:
        values = trace(run)
        for name in QUANTITIES:
            arrays[f"{run.name}/{name}/sha256"] = np.array(digest(values[name]))
            if name in STRIDED:
                arrays[f"{run.name}/{name}/strided"] = strided(values[name])
        for name in FINAL:
            arrays[f"{run.name}/{name}/sha256"] = np.array(digest(values[name]))
        arrays[f"{run.name}/bias/values"] = values["bias"]
        arrays[f"{run.name}/steps"] = np.array(len(values["t_s"]))
    np.savez_compressed(path, **arrays)


if __name__ == "__main__":
    record()
    print(f"wrote {GOLDEN_PATH} ({GOLDEN_PATH.stat().st_size / 1000:.0f} kB)")
