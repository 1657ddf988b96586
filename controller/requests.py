"""The operator's requests to the control loop: one small frozen dataclass each.

A request is what the API, the panel, the keyboard and scripts send; the loop applies it
between two steps through one handler table (`ControlLoop.HANDLERS`), and a loop in
another process receives it pickled as it is. `path` names its API route, the first line
of its docstring is the route's summary, and each number's `Bounds` (field metadata) its
unit, range and meaning. `check()` refuses a bad value before anything changes.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

from controller.bounds import Bounds
from controller.params import PARAMS

# The virtual master's bounds: a browser slider or a script must not command more.
MASTER_MAX_THETA_RAD_S = 0.5
MASTER_MAX_INSERTION_MM_S = 5.0
# An eye rotation's axis is a direction: one component at least this large.
MIN_AXIS_COMPONENT = 1e-6
AXIS_COMPONENT = Bounds("an axis component", "", -1000.0, 1000.0)
PRESET_NAME_MAX_CHARS = 64
# The paper's eye rotation, 10 deg: the panel's default angle.
PAPER_EYE_ANGLE_RAD = math.pi / 18


def bounded(bounds: Bounds, default: Any = MISSING, **more: Any) -> Any:
    """A dataclass field with its `Bounds` (a vector's: of each of its `size` components)
    and any more metadata: `meaning`, `size`, `min_magnitude`, `max_chars`."""
    return field(default=default, metadata={"bounds": bounds, **more})


def request_bounds(request: type[Request], name: str) -> Bounds:
    """The `Bounds` of field `name` of a request class (KeyError for a field without)."""
    for f in fields(request):
        if f.name == name and "bounds" in f.metadata:
            return f.metadata["bounds"]
    raise KeyError(f"{request.__name__} has no bounded field {name!r}")


@dataclass(frozen=True)
class Request:
    """What every operator request has: who sent it."""

    path: ClassVar[str] = ""
    method: ClassVar[str] = "POST"
    source: str = field(default="api", kw_only=True)

    @classmethod
    def summary(cls) -> str:
        """The first line of the docstring: the route's summary."""
        return (cls.__doc__ or cls.__name__).strip().splitlines()[0].rstrip(".")

    def check(self) -> None:
        """Raise ValueError naming the first value outside its `Bounds`."""
        for f in fields(self):
            bounds, value = f.metadata.get("bounds"), getattr(self, f.name)
            size = f.metadata.get("size")
            if bounds is None:
                continue
            if size is None:
                bounds.check(f.name, value)
                continue
            if not isinstance(value, tuple | list) or len(value) != size:
                raise ValueError(f"{f.name} must have {size} components, got {value!r}")
            for component in value:
                bounds.check(f"a component of {f.name}", component)
            smallest = f.metadata.get("min_magnitude", 0.0)
            if max(abs(v) for v in value) < smallest:
                raise ValueError(f"{f.name} must have a component of at least "
                                 f"{smallest:g} in magnitude")

    def moves(self) -> bool:
        """Whether this request may move the twin (refused while a replay is shown)."""
        return False


@dataclass(frozen=True)
class SetParams(Request):
    """Change some controller parameters (422 on bad input)."""

    path = "/params"
    method = "PUT"
    changes: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        for name, value in self.changes.items():
            if name not in PARAMS:
                raise ValueError(f"unknown controller parameter: {name}")
            PARAMS[name].check(name, value)


@dataclass(frozen=True)
class SetMaster(Request):
    """Hold a virtual-master command (ends a preset)."""

    path = "/master"
    theta1_rad_s: float = bounded(Bounds(
        "rotation rate about the RCM, theta1", "rad/s", -MASTER_MAX_THETA_RAD_S,
        MASTER_MAX_THETA_RAD_S), 0.0)
    theta2_rad_s: float = bounded(Bounds(
        "rotation rate about the RCM, theta2", "rad/s", -MASTER_MAX_THETA_RAD_S,
        MASTER_MAX_THETA_RAD_S), 0.0)
    insertion_mm_s: float = bounded(Bounds(
        "insertion speed along the tool, positive inwards", "mm/s",
        -MASTER_MAX_INSERTION_MM_S, MASTER_MAX_INSERTION_MM_S), 0.0)

    def moves(self) -> bool:
        return any(v != 0 for v in (self.theta1_rad_s, self.theta2_rad_s,
                                    self.insertion_mm_s))


@dataclass(frozen=True)
class PlayPreset(Request):
    """Play a master preset from now."""

    path = "/master/preset"
    name: str = field(metadata={"meaning": "a preset name from GET /api/master",
                                "max_chars": PRESET_NAME_MAX_CHARS})

    def check(self) -> None:
        if not isinstance(self.name, str) or not 0 < len(self.name) <= PRESET_NAME_MAX_CHARS:
            raise ValueError(f"a preset name is 1 to {PRESET_NAME_MAX_CHARS} characters, "
                             f"got {self.name!r}")

    def moves(self) -> bool:
        return True


@dataclass(frozen=True)
class RotateEye(Request):
    """Rotate the eye about its centre from now."""

    path = "/eye-rotation"
    angle_rad: float = bounded(Bounds("rotation angle, within +-pi/2", "rad", -math.pi / 2,
                                      math.pi / 2, symbol="angle", slider=(-0.5, 0.5),
                                      step=0.001))
    axis: tuple[float, float, float] = bounded(
        AXIS_COMPONENT, (0.0, 1.0, 0.0), size=3, min_magnitude=MIN_AXIS_COMPONENT,
        meaning="rotation axis through the eye centre (base frame; any length)")
    duration_s: float = bounded(Bounds("ramp duration, 0 for a step", "s", 0.0, 60.0), 0.5)

    def moves(self) -> bool:
        return True


@dataclass(frozen=True)
class EStop(Request):
    """Latch the emergency stop."""

    path = "/estop"


@dataclass(frozen=True)
class EStopReset(Request):
    """Release the emergency stop (and clear the supervisor's trips)."""

    path = "/estop/reset"


@dataclass(frozen=True)
class Reset(Request):
    """Reset the twin to the scenario's initial state."""

    path = "/reset"

    def moves(self) -> bool:
        return True


@dataclass(frozen=True)
class ResetLearning(Request):
    """Set the approximator's W and b to zero."""

    path = "/reset-learning"


@dataclass(frozen=True)
class Pause(Request):
    """Stop stepping the twin (changes still apply)."""

    path = "/pause"


@dataclass(frozen=True)
class Resume(Request):
    """Step the twin again."""

    path = "/resume"


# Every request, in the order the API documents them.
REQUESTS: tuple[type[Request], ...] = (SetParams, SetMaster, PlayPreset, RotateEye, EStop,
                                       EStopReset, Reset, ResetLearning, Pause, Resume)
