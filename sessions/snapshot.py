"""Snapshot of a running twin's state, so a recording started mid-run can be re-simulated.

A session recorded from the first step needs no snapshot: the scenario, seed and
parameters rebuild its initial state. The console may start recording at any time,
though; then `capture_state(sim)` taken between two steps (on the loop thread) holds
everything `Simulation.step` depends on besides the scenario and the parameters: joints,
eye state, active eye rotations, noise generator state, the learned W and b, the RCM
point in use and the rcm-shift module's state (from version 2; a version 1 snapshot
restores without them).
`restore_state(sim, state)` puts it back. The snapshot is JSON-ready; arrays that can
be large (W is 5 x 2 x k) are stored as zlib-compressed raw float64, so they come back
bit for bit. On the loop's own thread, `copy_state(sim)` takes the copy in microseconds
and `encode_state` turns it into the snapshot on another thread, so the loop does not
spend the milliseconds that packing W takes.
"""

from __future__ import annotations

import base64
import copy
import zlib
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from controller.rcm_shift import ShiftState
from controller.simulation import Simulation
from controller.step import LearningState
from controller.twin.eye import EyeState
from controller.twin.plant import EyeRotation, PlantState

SNAPSHOT_VERSION = 2
READABLE_VERSIONS = (1, 2)


def pack_array(array: np.ndarray) -> dict[str, Any]:
    """A float64 array as {shape, zlib_base64} (exact)."""
    data = np.ascontiguousarray(array, dtype="<f8")
    return {"shape": list(data.shape),
            "zlib_base64": base64.b64encode(zlib.compress(data.tobytes())).decode("ascii")}


def unpack_array(packed: dict[str, Any]) -> np.ndarray:
    raw = zlib.decompress(base64.b64decode(packed["zlib_base64"]))
    return np.frombuffer(raw, dtype="<f8").reshape(packed["shape"]).astype(float)


def _encode(value: Any) -> Any:
    """A state field as JSON: arrays tagged with their dtype, numpy scalars as Python."""
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _decode(value: Any) -> Any:
    if isinstance(value, dict) and "ndarray" in value:
        return np.array(value["ndarray"], dtype=value["dtype"])
    return value


def _fields_of(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    # Every dataclass field, whatever the twin's state holds today (it grows as the
    # eye model does); restore_state hands them back to the same constructor.
    return {f.name: _encode(getattr(obj, f.name)) for f in fields(obj) if f.name not in skip}


@dataclass(frozen=True)
class TwinState:
    """A copy of everything `capture_state` encodes, taken in well under a millisecond, so
    that the control loop's thread only copies and another thread encodes
    (`encode_state`; packing W takes a few milliseconds)."""

    step_index: int
    plant: PlantState
    events: tuple[EyeRotation, ...]
    rng: dict[str, Any]
    weights: np.ndarray
    bias: np.ndarray
    rcm_point_mm: np.ndarray
    shift: ShiftState


def copy_state(sim: Simulation) -> TwinState:
    """The state of `sim` between two steps, copied (cheap; call on the loop thread)."""
    return TwinState(sim.step_index, copy.deepcopy(sim.plant_state), tuple(sim.events),
                     sim.rng.bit_generator.state, sim.learning.weights.copy(),
                     sim.learning.bias.copy(), sim.rcm_point_mm.copy(), sim.shift)


def encode_state(state: TwinState) -> dict[str, Any]:
    """A `copy_state` copy as the JSON-ready snapshot (any thread)."""
    plant = state.plant
    return {
        "version": SNAPSHOT_VERSION,
        "step_index": state.step_index,
        "plant": _fields_of(plant, skip=("eye",)),
        "eye": _fields_of(plant.eye),
        "events": [{**asdict(e), "axis": list(e.axis)} for e in state.events],
        "rng": state.rng,
        "learning": {"weights": pack_array(state.weights), "bias": pack_array(state.bias)},
        "rcm_point_mm": state.rcm_point_mm.tolist(),
        "shift": asdict(state.shift),
    }


def capture_state(sim: Simulation) -> dict[str, Any]:
    """Everything that evolves in `sim` between steps, JSON-ready. Call between steps."""
    return encode_state(copy_state(sim))


def restore_state(sim: Simulation, state: dict[str, Any]) -> None:
    """Put a `capture_state` snapshot back into `sim` (same scenario and software).
    Raises ValueError on a snapshot that does not fit this simulation; `sim` is
    unchanged then."""
    try:
        if state.get("version") not in READABLE_VERSIONS:
            raise ValueError(f"unsupported snapshot version {state.get('version')!r}")
        eye = EyeState(**{k: _decode(v) for k, v in state["eye"].items()})
        plant_state = PlantState(**{k: _decode(v) for k, v in state["plant"].items()},
                                 eye=eye)
        events = [EyeRotation(**{**e, "axis": tuple(float(v) for v in e["axis"])})
                  for e in state["events"]]
        learning = LearningState(unpack_array(state["learning"]["weights"]),
                                 unpack_array(state["learning"]["bias"]))
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        step_index = int(state["step_index"])
        rcm_point_mm, shift = sim.rcm_point_mm, sim.shift
        if state["version"] >= 2:
            rcm_point_mm = np.array([float(v) for v in state["rcm_point_mm"]])
            shift = _shift_state(state["shift"])
    except (KeyError, TypeError, ValueError, zlib.error) as exc:
        raise ValueError(f"invalid twin state snapshot: {exc}") from exc
    if np.shape(plant_state.q_mm) != (5,):
        raise ValueError("invalid twin state snapshot: q_mm must have 5 values")
    if learning.weights.shape != sim.learning.weights.shape:
        raise ValueError(f"invalid twin state snapshot: W has shape {learning.weights.shape}, "
                         f"this scenario's approximator needs {sim.learning.weights.shape}")
    if rcm_point_mm.shape != (3,):
        raise ValueError("invalid twin state snapshot: rcm_point_mm must have 3 values")
    sim.plant_state = plant_state
    sim.events = events
    sim.learning = learning
    sim.rng = rng
    sim.step_index = step_index
    sim.rcm_point_mm = rcm_point_mm
    sim.shift = shift


def _shift_state(encoded: dict[str, Any]) -> ShiftState:
    """ShiftState from its `asdict` (lists back to tuples)."""
    def vector(value: Any) -> tuple[float, float, float] | None:
        return None if value is None else tuple(float(v) for v in value)  # type: ignore[return-value]

    # measurable and offset_mm came later: a snapshot without them had no cap to count
    # toward and takes no secant from its last shift.
    return ShiftState(bool(encoded["active"]), float(encoded["stiffness_mN_per_mm"]),
                      float(encoded["below_beta_s"]), vector(encoded["force_mN"]),
                      vector(encoded["shift_mm"]), bool(encoded.get("measurable", False)),
                      vector(encoded.get("offset_mm", (0.0, 0.0, 0.0))))
