"""A `Sample` as one fixed-size row of float64, for the pipe out of the loop's process.

Pickling a sample costs about 30 us, a third of a 1 kHz tick's compute; filling a
preallocated row costs a few. Every value survives exactly: float64 copies bit for bit,
integers (the step) are exact below 2**53, the strings are indices into their fixed
vocabularies, and an absent optional field (a robot's twin-only values, an undefined
pivot) is a cleared bit in the row's presence mask rather than a NaN, so a NaN that the
plant really reported is still a NaN.
"""

from __future__ import annotations

import numpy as np

from controller.params import STRATEGIES
from controller.simulation import Sample
from controller.step import MODULES, OperatorCommand

# (field, number of floats); the row starts with the presence mask.
_LAYOUT: tuple[tuple[str, int], ...] = (
    ("step", 1), ("t_s", 1), ("q_mm", 5), ("qdot_cmd_mm_s", 5), ("tau_abc_mN", 3),
    ("tau_xyz_mN", 3), ("tau_norm_mN", 1), ("true_force_mN", 3), ("theta_rad", 2),
    ("theta_rate_rad_s", 2), ("rcm_point_mm", 3), ("pivot_mm", 3), ("trocar_mm", 3),
    ("tip_mm", 3), ("gimbal_a_mm", 3), ("tool_axis", 3), ("rcm_error_mm", 1),
    ("eye_rotation", 9), ("master", 3), ("strategy", 1), ("module", 1), ("learning", 1),
    ("kappa_norm", 1), ("at_limit", 5),
)
# Fields that may be None, with their bit in the presence mask.
_OPTIONAL = {"true_force_mN": 1, "pivot_mm": 2, "trocar_mm": 4, "rcm_error_mm": 8,
             "eye_rotation": 16}
_ARRAYS = ("q_mm", "qdot_cmd_mm_s", "tau_abc_mN", "tau_xyz_mN", "theta_rad",
           "theta_rate_rad_s", "rcm_point_mm", "tip_mm", "gimbal_a_mm", "tool_axis")


def _slices() -> dict[str, slice]:
    slices, start = {}, 1
    for name, size in _LAYOUT:
        slices[name] = slice(start, start + size)
        start += size
    return slices


_SLICE = _slices()
ROW_FLOATS = 1 + sum(size for _, size in _LAYOUT)
ROW_BYTES = 8 * ROW_FLOATS
_STRATEGY_INDEX = {name: i for i, name in enumerate(STRATEGIES)}
_MODULE_INDEX = {name: i for i, name in enumerate(MODULES)}


def encode_sample(sample: Sample, row: np.ndarray | None = None) -> bytes:
    """The row of `sample` as bytes; `row` (ROW_FLOATS float64) is reused if given."""
    row = np.empty(ROW_FLOATS) if row is None else row
    s = _SLICE
    mask = 0
    for name, bit in _OPTIONAL.items():
        value = getattr(sample, name)
        if value is None:
            row[s[name]] = 0.0
        else:
            mask |= bit
            row[s[name]] = np.ravel(value)
    row[0] = mask
    row[1] = sample.step
    row[2] = sample.t_s
    for name in _ARRAYS:
        row[s[name]] = getattr(sample, name)
    row[s["tau_norm_mN"]] = sample.tau_norm_mN
    master = sample.master
    row[s["master"]] = (master.theta_rad_s[0], master.theta_rad_s[1], master.insertion_mm_s)
    row[s["strategy"]] = _STRATEGY_INDEX[sample.strategy]
    row[s["module"]] = _MODULE_INDEX[sample.module]
    row[s["learning"]] = sample.learning
    row[s["kappa_norm"]] = sample.kappa_norm
    row[s["at_limit"]] = sample.at_limit
    return row.tobytes()


def decode_sample(data: bytes) -> Sample:
    """The `Sample` of a row made by `encode_sample` (its arrays are read-only views)."""
    if len(data) != ROW_BYTES:
        raise ValueError(f"a sample row is {ROW_BYTES} bytes, got {len(data)}")
    row = np.frombuffer(data, dtype=np.float64)
    s = _SLICE
    mask = int(row[0])

    def optional(name: str) -> np.ndarray | None:
        return row[s[name]] if mask & _OPTIONAL[name] else None

    eye_rotation = optional("eye_rotation")
    rcm_error = optional("rcm_error_mm")
    master = row[s["master"]]
    return Sample(
        step=int(row[1]), t_s=float(row[2]),
        **{name: row[s[name]] for name in _ARRAYS},
        tau_norm_mN=float(row[s["tau_norm_mN"]][0]),
        true_force_mN=optional("true_force_mN"), pivot_mm=optional("pivot_mm"),
        trocar_mm=optional("trocar_mm"),
        rcm_error_mm=None if rcm_error is None else float(rcm_error[0]),
        eye_rotation=None if eye_rotation is None else eye_rotation.reshape(3, 3),
        master=OperatorCommand(master[:2], float(master[2])),
        strategy=STRATEGIES[int(row[s["strategy"]][0])],
        module=MODULES[int(row[s["module"]][0])],
        learning=bool(row[s["learning"]][0]), kappa_norm=float(row[s["kappa_norm"]][0]),
        at_limit=row[s["at_limit"]] != 0.0)
