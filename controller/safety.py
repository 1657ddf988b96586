"""The safety supervisor: the last word between the controller and the plant.

`Supervisor` sees only the plant's reading and health, the commanded joint velocity and
its `SafetyLimits`. Once per step the control cycle asks it `check(reading, health,
step, t_s)`: may the plant move? (a `Trip`, one of TRIP_REASONS, stops motion and
freezes learning, latched until `reset`), and `limit(qdot, q, step_s)`: the command
clamped to the joint-speed and joint limits (a `Limited`; CLAMP_REASONS). The emergency
stop is a latch of its own (`latch_estop`, `release_estop`).
Units: mN, mm, mm/s, s. Why and how: docs/modules.md.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from controller.plant import PlantHealth, PlantReading
from controller.scenario import ScenarioError, parse_override

DEFAULT_FORCE_LIMIT_MN = 1500.0

TRIP_REASONS = {
    "force-limit": "the trocar force is above the hard limit",
    "stale-sensor": "sensor data missing or stale",
    "disconnected": "the plant is not connected",
    "robot-restarted": "the robot restarted",
    "robot-fault": "the robot reports a fault",
    "invalid-command": "the controller commanded a non-finite joint velocity",
}
CLAMP_REASONS = ("joint-speed", "joint-limit", "stale-hold")


class SafetyConfigError(ValueError):
    """A [safety] table or override that is not valid; the message names it."""


class ResetRefusedError(Exception):
    """A safety reset asked for while the cause of a trip persists."""


@dataclass(frozen=True)
class SafetyLimits:
    """The supervisor's limits (a scenario's [safety] table overrides any of them).

    force_limit_mN: hard limit on the measured |tau| (sensor reading).
    max_joint_speed_mm_s: per joint; the default sits above what the twin's scenarios
        command (about 12 mm/s at most) and what the virtual master can ask for.
    joint_lower_mm, joint_upper_mm: 5 values each; empty = the robot model's range.
    max_stale_periods: a reading this many periods old stops motion (a hold).
    max_stale_s: a reading that old as well (s, by the command round trip) latches the
        stale-sensor trip; 0 latches it at max_stale_periods.
    sensor_range_mN: a force component beyond it is out of range (packet rejected).
    joint_reading_margin_mm: a joint reading further than this outside the robot's
        range is out of range (packet rejected).
    disconnect_timeout_s: a network plant that hears nothing valid for this long
        counts as disconnected.
    """

    force_limit_mN: float = DEFAULT_FORCE_LIMIT_MN
    max_joint_speed_mm_s: float = 20.0
    joint_lower_mm: tuple[float, ...] = ()
    joint_upper_mm: tuple[float, ...] = ()
    max_stale_periods: int = 3
    max_stale_s: float = 0.25
    sensor_range_mN: float = 10_000.0
    joint_reading_margin_mm: float = 1.0
    disconnect_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("force_limit_mN", "max_joint_speed_mm_s", "sensor_range_mN",
                     "disconnect_timeout_s"):
            value = getattr(self, name)
            if not _is_number(value) or not value > 0 or not math.isfinite(value):
                raise SafetyConfigError(f"safety.{name} must be a finite number > 0, "
                                        f"got {value!r}")
        for name in ("joint_reading_margin_mm", "max_stale_s"):
            value = getattr(self, name)
            if not _is_number(value) or not 0 <= value < math.inf:
                raise SafetyConfigError(f"safety.{name} must be a finite number >= 0, "
                                        f"got {value!r}")
        if isinstance(self.max_stale_periods, bool) or \
                not isinstance(self.max_stale_periods, int) or self.max_stale_periods < 1:
            raise SafetyConfigError("safety.max_stale_periods must be an integer >= 1, "
                                    f"got {self.max_stale_periods!r}")
        for name in ("joint_lower_mm", "joint_upper_mm"):
            values = getattr(self, name)
            if len(values) not in (0, 5) or not all(_is_number(v) and math.isfinite(v)
                                                    for v in values):
                raise SafetyConfigError(f"safety.{name} must be 5 finite numbers (mm) or "
                                        f"empty for the robot's range, got {values!r}")
        if self.joint_lower_mm and self.joint_upper_mm and not all(
                lo < hi for lo, hi in zip(self.joint_lower_mm, self.joint_upper_mm,
                                          strict=True)):
            raise SafetyConfigError("safety.joint_lower_mm must be below "
                                    "safety.joint_upper_mm for every joint")

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> SafetyLimits:
        """From a [safety] table; unknown keys and bad values raise SafetyConfigError."""
        if not isinstance(values, dict):
            raise SafetyConfigError("[safety] must be a table")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise SafetyConfigError(f"unknown safety key {unknown[0]!r}; known: "
                                    f"{', '.join(sorted(known))}")
        converted: dict[str, Any] = {}
        for key, value in values.items():
            if key in ("joint_lower_mm", "joint_upper_mm"):
                if not isinstance(value, list | tuple):
                    raise SafetyConfigError(f"safety.{key} must be a list of 5 numbers")
                value = tuple(float(v) if _is_number(v) else v for v in value)
            elif key != "max_stale_periods" and _is_number(value):
                value = float(value)
            converted[key] = value
        return cls(**converted)

    @classmethod
    def from_scenario_raw(cls, raw: dict[str, Any]) -> SafetyLimits:
        """From a scenario's raw TOML dict (its [safety] table; defaults without one)."""
        return cls.from_mapping(dict(raw.get("safety", {}) or {}))

    def joint_range(self, robot_lower_mm: np.ndarray,
                    robot_upper_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint position limits in force (mm): these, or the robot's range."""
        lower = np.array(self.joint_lower_mm or robot_lower_mm, dtype=float)
        upper = np.array(self.joint_upper_mm or robot_upper_mm, dtype=float)
        return lower, upper

    def reading_bounds(self, robot_lower_mm: np.ndarray, robot_upper_mm: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, float]:
        """(lowest, highest joint reading, largest force component) a valid packet holds."""
        margin = self.joint_reading_margin_mm
        return (np.asarray(robot_lower_mm, dtype=float) - margin,
                np.asarray(robot_upper_mm, dtype=float) + margin, self.sensor_range_mN)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def with_safety_overrides(raw: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of a scenario's raw dict with [safety] values set (validated), so that the
    limits in force travel with the scenario (into recordings' metadata)."""
    if not overrides:
        return raw
    safety = {**dict(raw.get("safety", {}) or {}), **overrides}
    SafetyLimits.from_mapping(safety)  # raises SafetyConfigError naming the problem
    return {**raw, "safety": safety}


@dataclass(frozen=True)
class Trip:
    """One trip: why (a key of TRIP_REASONS), when (the step whose command it zeroed,
    and its time), a line of detail, and the values involved (e.g. age_periods,
    force_mN and limit_mN)."""

    reason: str
    step: int
    t_s: float
    detail: str
    values: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"reason": self.reason, "step": self.step, "t_s": self.t_s,
                "detail": self.detail, "what": TRIP_REASONS[self.reason],
                "values": dict(self.values)}


@dataclass(frozen=True)
class Limited:
    """A command after `Supervisor.limit`: qdot_mm_s as sent, the clamps that acted
    (CLAMP_REASONS), the joints stopped at a position limit, and a line of detail."""

    qdot_mm_s: np.ndarray
    clamps: tuple[str, ...]
    at_limit: np.ndarray
    detail: str = ""


class Supervisor:
    """Trips, clamps and the emergency-stop latch of one loop (see the module text).

    joint_lower_mm, joint_upper_mm: the robot model's range (used where the limits
    name none). trips: False for a supervisor that only clamps (the re-simulation's,
    which takes the trips from the recording). Call everything from the loop's thread;
    `state_dict` from any thread (it reads values the loop replaces, never mutates in
    place).
    """

    def __init__(self, limits: SafetyLimits, joint_lower_mm: np.ndarray,
                 joint_upper_mm: np.ndarray, *, trips: bool = True) -> None:
        self.limits = limits
        self.trips_enabled = trips
        self.lower_mm, self.upper_mm = limits.joint_range(joint_lower_mm, joint_upper_mm)
        self._limits_dict = {**limits.to_dict(), "joint_lower_mm": self.lower_mm.tolist(),
                             "joint_upper_mm": self.upper_mm.tolist()}
        # Python floats: the per-step bound checks loop over five joints.
        self._bounds = tuple(zip(self.lower_mm.tolist(), self.upper_mm.tolist(), strict=True))
        self.estop = False
        self.trips: dict[str, Trip] = {}
        self.clamping: tuple[str, ...] = ()
        self.trip_counts: dict[str, int] = dict.fromkeys(TRIP_REASONS, 0)
        self.clamp_counts: dict[str, int] = dict.fromkeys(CLAMP_REASONS, 0)
        self.held_steps = 0
        self.resets = 0
        self._last_reading: PlantReading | None = None
        self._last_health: PlantHealth | None = None
        self._restarts_seen: int | None = None

    @property
    def motion_allowed(self) -> bool:
        return not self.estop and not self.trips

    # ---- the per-step checks -----------------------------------------------------------

    def check(self, reading: PlantReading | None, health: PlantHealth, step: int,
              t_s: float) -> list[Trip]:
        """Latch the trips this reading and health call for; return the new ones."""
        self._last_reading, self._last_health = reading, health
        if not self.trips_enabled:
            return []
        new: list[Trip] = []
        for reason, detail, values in self._causes(reading, health):
            if reason not in self.trips:
                new.append(self._trip(reason, step, t_s, detail, values))
        restarted = self._restarts_seen is not None and health.restarts > self._restarts_seen
        if restarted and "robot-restarted" not in self.trips:
            new.append(self._trip("robot-restarted", step, t_s,
                                  f"restart {health.restarts}",
                                  {"restarts": health.restarts}))
        self._restarts_seen = health.restarts
        if not self.motion_allowed:
            self.held_steps += 1
        return new

    def _causes(self, reading: PlantReading | None,
                health: PlantHealth) -> list[tuple[str, str, dict[str, Any]]]:
        """The trip reasons the plant's state calls for now (restarts aside), each with
        its detail line and values."""
        causes: list[tuple[str, str, dict[str, Any]]] = []
        if not health.connected:
            causes.append(("disconnected", health.detail or "no link to the plant", {}))
        if reading is None:
            if health.connected:
                causes.append(("stale-sensor", "no reading yet", {}))
            return causes
        limit, limit_s = self.limits.max_stale_periods, self.limits.max_stale_s
        if reading.age_periods >= limit and reading.age_s >= limit_s:
            causes.append(("stale-sensor", f"newest reading {reading.age_periods} periods, "
                                           f"{reading.age_s:.3f} s old (limits {limit}, "
                                           f"{limit_s:g} s)",
                           {"age_periods": reading.age_periods, "limit_periods": limit,
                            "age_s": reading.age_s, "limit_s": limit_s}))
        force = math.hypot(*reading.tau_abc_mN.tolist())
        if force > self.limits.force_limit_mN:
            causes.append(("force-limit", f"|tau| {force:.0f} mN > "
                                          f"{self.limits.force_limit_mN:g} mN",
                           {"force_mN": force, "limit_mN": self.limits.force_limit_mN}))
        if reading.robot_fault:
            causes.append(("robot-fault", "the robot reports a stop of its own", {}))
        return causes

    def _trip(self, reason: str, step: int, t_s: float, detail: str,
              values: dict[str, Any] | None = None) -> Trip:
        trip = Trip(reason, int(step), float(t_s), detail, dict(values or {}))
        self.trips = {**self.trips, reason: trip}
        self.trip_counts = {**self.trip_counts, reason: self.trip_counts[reason] + 1}
        return trip

    def limit(self, qdot_mm_s: np.ndarray, q_mm: np.ndarray, step_s: float, step: int,
              t_s: float) -> Limited | Trip:
        """The command clamped to the speed and position limits, or a Trip (latched)
        when the command is not a finite 5-vector."""
        qdot = np.asarray(qdot_mm_s, dtype=float)
        if qdot.shape != (5,) or not np.isfinite(qdot).all():
            return self._trip("invalid-command", step, t_s, f"qdot {qdot.tolist()}",
                              {"qdot_mm_s": [v if math.isfinite(v) else None
                                             for v in qdot.ravel().tolist()]})
        clamps: list[str] = []
        details: list[str] = []
        speed = np.abs(qdot)
        ratio = float(speed.max()) / self.limits.max_joint_speed_mm_s
        if ratio > 1.0:
            clamps.append("joint-speed")
            details.append(f"q{int(speed.argmax()) + 1} at {speed.max():.2f} mm/s scaled to "
                           f"{self.limits.max_joint_speed_mm_s:g} mm/s")
            qdot = qdot / ratio
        scale, stopped = self._position_scale(np.asarray(q_mm, dtype=float), qdot * step_s)
        if scale < 1.0:
            clamps.append("joint-limit")
            joints = ", ".join(f"q{j + 1}" for j in np.flatnonzero(stopped))
            details.append(f"{joints} stopped at a joint limit")
            qdot = qdot * scale
        for reason in clamps:
            self.clamp_counts = {**self.clamp_counts, reason: self.clamp_counts[reason] + 1}
        self.clamping = tuple(clamps)
        return Limited(qdot, tuple(clamps), stopped, "; ".join(details))

    def _position_scale(self, q_mm: np.ndarray,
                        dq_mm: np.ndarray) -> tuple[float, np.ndarray]:
        """The largest factor in [0, 1] for the step dq that keeps every joint inside
        its limits, and the joints that bind (moving outward at their limit)."""
        per_joint = [1.0] * 5
        for j, (q, dq, (lo, hi)) in enumerate(zip(q_mm.tolist(), dq_mm.tolist(),
                                                  self._bounds, strict=True)):
            if dq != 0:
                room = (hi - q) if dq > 0 else (lo - q)
                per_joint[j] = min(1.0, max(room / dq, 0.0))
        scale = min(per_joint)
        stopped = np.array(per_joint) <= scale if scale < 1.0 else np.zeros(5, dtype=bool)
        return scale, stopped

    def no_clamp(self) -> None:
        """A held step: no command, so no clamp is acting."""
        self.clamping = ()

    def stale_hold(self, reading: PlantReading) -> bool:
        """Hold this step for stale data (max_stale_periods old, trip or not): True
        (counted as the stale-hold clamp) or False."""
        if reading.age_periods < self.limits.max_stale_periods:
            return False
        self.clamp_counts = {**self.clamp_counts,
                             "stale-hold": self.clamp_counts["stale-hold"] + 1}
        self.clamping = ("stale-hold",)
        return True

    # ---- operator actions ---------------------------------------------------------------

    def latch_estop(self) -> bool:
        """Latch the emergency stop; False if it was latched already."""
        if self.estop:
            return False
        self.estop = True
        return True

    def release_estop(self) -> bool:
        if not self.estop:
            return False
        self.estop = False
        return True

    def reset(self) -> list[str]:
        """Clear every latched trip; returns the reasons cleared. Refused (nothing
        changes) while a cause persists in the latest reading and health."""
        if not self.trips:
            return []
        health = self._last_health
        persisting = [] if health is None else self._causes(self._last_reading, health)
        if persisting:
            raise ResetRefusedError(
                "the safety trip cannot be reset while its cause persists: " +
                "; ".join(f"{reason} ({detail})" for reason, detail, _ in persisting))
        cleared = list(self.trips)
        self.trips = {}
        self.resets += 1
        return cleared

    # ---- reading ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The `safety` object of /api/state (JSON-ready)."""
        trips = self.trips
        return {
            "motion_enabled": not self.estop and not trips,
            "estop": self.estop,
            "tripped": list(trips),
            "trips": [trip.to_dict() for trip in trips.values()],
            "clamping": list(self.clamping),
            "counters": {"trips": dict(self.trip_counts),
                         "clamped_steps": dict(self.clamp_counts),
                         "held_steps": self.held_steps, "resets": self.resets},
            "limits": copy.deepcopy(self._limits_dict),
        }


def split_safety_overrides(texts: list[str]) -> tuple[list[str], dict[str, Any]]:
    """`--set` texts -> (the others, {safety key: value} for the `safety.KEY=VALUE`
    ones), so that the supervisor's limits can be set on any scenario. Raises
    SafetyConfigError for a malformed safety override."""
    others: list[str] = []
    safety: dict[str, Any] = {}
    for text in texts:
        if not text.strip().startswith("safety."):
            others.append(text)
            continue
        try:
            key, value = parse_override(text)
        except ScenarioError as exc:
            raise SafetyConfigError(str(exc)) from exc
        safety[key.removeprefix("safety.")] = value
    return others, safety
