"""Scenarios: every physical constant and protocol of a run, in one TOML file.

Built-in scenarios live in controller/scenarios/*.toml; `rcm-console scenarios show NAME`
prints one so a user can copy, edit and run it. Overrides use dotted keys
(`controller.beta_mN=50`); a key that is unique across sections may be given bare
(`beta_mN=50`).
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from controller.clock import TIME_TOLERANCE_S
from controller.master import Segment
from controller.params import ControllerParams
from controller.twin.eye import EyeParams
from controller.twin.plant import EyeRotation, PlantParams
from controller.twin.sensor import SensorParams


class ScenarioError(ValueError):
    """A scenario cannot be found, parsed or validated; the message names the problem."""


_SECTIONS = ("run", "robot", "controller", "rbf", "eye", "sensor", "master", "safety")


@dataclass(frozen=True)
class RbfConfig:
    """p: centres per joint (k = p^5); sigma_mm: bandwidth (0 means Eq. 25)."""

    p: int = 5
    sigma_mm: float = 15.2


@dataclass(frozen=True)
class MasterConfig:
    """kind "script": segments; kind "sweep": theta_rad_s and legs, max_duration_s (twin
    time) a cap."""

    kind: str
    segments: tuple[Segment, ...] = ()
    theta_rad_s: tuple[float, float] = (0.0, 0.0)
    legs: int = 4
    max_duration_s: float = 2000.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    step_s: float
    seed: int
    initial_q_mm: np.ndarray
    urdf: str
    controller: ControllerParams
    rbf: RbfConfig
    plant: PlantParams
    master: MasterConfig
    events: tuple[EyeRotation, ...]
    raw: dict[str, Any]


def scenario_dir() -> Path:
    return Path(str(resources.files("controller") / "scenarios"))


def builtin_names() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def scenario_text(name_or_path: str) -> str:
    """The TOML text of a built-in scenario or a file."""
    path = resolve_path(name_or_path)
    return path.read_text()


def resolve_path(name_or_path: str) -> Path:
    builtin = scenario_dir() / f"{name_or_path}.toml"
    if builtin.is_file():
        return builtin
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if path.is_file():
            return path
        raise ScenarioError(f"scenario file {name_or_path!r} not found")
    raise ScenarioError(f"unknown scenario {name_or_path!r}; built-in: "
                        f"{', '.join(builtin_names())} (or a path to a .toml file)")


def parse_override(text: str) -> tuple[str, Any]:
    """'section.key=value' -> (key path, value parsed as a TOML value or a bare string)."""
    if "=" not in text:
        raise ScenarioError(f"override {text!r} must look like key=value")
    key, value_text = (s.strip() for s in text.split("=", 1))
    try:
        value = tomllib.loads(f"v = {value_text}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text
    return key, value


def apply_overrides(raw: dict[str, Any], overrides: list[tuple[str, Any]]) -> dict[str, Any]:
    """A copy of raw with overrides applied; unknown keys and type changes are errors.
    A number indexes a list of tables: `events.0.angle_rad` is the first event's angle."""
    out = copy.deepcopy(raw)
    for key, value in overrides:
        parts = key.split(".")
        if len(parts) == 1:
            owners = [s for s in _SECTIONS if isinstance(out.get(s), dict) and key in out[s]]
            if len(owners) != 1:
                raise ScenarioError(f"unknown key {key!r}" if not owners else
                                    f"key {key!r} is ambiguous; use one of "
                                    f"{', '.join(f'{o}.{key}' for o in owners)}")
            parts = [owners[0], key]
        node: Any = out
        for part in parts[:-1]:
            node = _child(node, part)
            if not isinstance(node, dict | list):
                raise ScenarioError(f"unknown key {key!r}")
        if not isinstance(node, dict):
            raise ScenarioError(f"unknown key {key!r}")
        leaf = parts[-1]
        if leaf not in node:
            raise ScenarioError(f"unknown key {key!r}")
        node[leaf] = _coerce(key, node[leaf], value)
    return out


def _child(node: dict[str, Any] | list[Any], part: str) -> Any:
    """node[part], or item `part` of a list of tables; None if there is none."""
    if isinstance(node, list):
        return node[int(part)] if part.isdecimal() and int(part) < len(node) else None
    return node.get(part)


def _coerce(key: str, old: Any, new: Any) -> Any:
    if isinstance(old, bool):
        if isinstance(new, bool):
            return new
    elif isinstance(old, int | float) and isinstance(new, int | float) \
            and not isinstance(new, bool):
        return float(new) if isinstance(old, float) else new
    elif (isinstance(old, str) and isinstance(new, str)) or (
            isinstance(old, list) and isinstance(new, list)):
        return new
    raise ScenarioError(f"invalid value for {key}: expected {type(old).__name__}, "
                        f"got {new!r}")


def load_scenario(name_or_path: str, overrides: list[str] | None = None) -> Scenario:
    """Load, override and validate a scenario."""
    path = resolve_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: invalid TOML: {exc}") from exc
    # Old step counts become seconds at the file's own step, before an override of the
    # step: `--set run.step_s=0.01` then plays the same script ten times as many steps.
    try:
        raw = in_seconds(raw)
    except (KeyError, TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: {exc}") from exc
    raw = apply_overrides(raw, [parse_override(o) for o in overrides or []])
    try:
        return build_scenario(raw)
    except (KeyError, TypeError) as exc:
        raise ScenarioError(f"{path}: missing or malformed entry: {exc}") from exc
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def _section(raw: dict[str, Any], name: str) -> dict[str, Any]:
    value = raw.get(name, {})
    if not isinstance(value, dict):
        raise ScenarioError(f"[{name}] must be a table")
    return value


def _construct(cls: type, section: dict[str, Any], name: str) -> Any:
    try:
        return cls(**section)
    except TypeError as exc:
        raise ScenarioError(f"[{name}]: {exc}") from exc


def in_seconds(raw: dict[str, Any]) -> dict[str, Any]:
    """A copy of raw whose master durations are in seconds: a script segment's `steps`
    becomes `duration_s`, a sweep's `max_steps` `max_duration_s`, each at raw's own
    `run.step_s` (the scenario files before the time base was seconds, and recordings
    of them, count in steps)."""
    master = raw.get("master")
    if not isinstance(master, dict) or not ("max_steps" in master or any(
            isinstance(s, dict) and "steps" in s for s in master.get("segments", []))):
        return raw
    step_s = float(raw["run"]["step_s"])
    out = copy.deepcopy(raw)
    master = out["master"]
    for segment in master.get("segments", []):
        if isinstance(segment, dict) and "steps" in segment:
            if "duration_s" in segment:
                raise ScenarioError("a master segment gives both steps and duration_s")
            segment["duration_s"] = int(segment.pop("steps")) * step_s
    if "max_steps" in master:
        master["max_duration_s"] = int(master.pop("max_steps")) * step_s
    return out


def build_scenario(raw: dict[str, Any]) -> Scenario:
    raw = in_seconds(raw)
    run = _section(raw, "run")
    robot = _section(raw, "robot")
    step_s = float(run["step_s"])
    if not 1e-4 <= step_s <= 1.0:
        raise ScenarioError(f"run.step_s must be in [0.0001, 1] s, got {step_s}")
    seed = run.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"run.seed must be a non-negative integer, got {seed!r}")
    initial_q = np.asarray(robot.get("initial_q_mm", [0.0] * 5), dtype=float)
    if initial_q.shape != (5,) or not np.isfinite(initial_q).all():
        raise ScenarioError("robot.initial_q_mm must be 5 finite numbers")

    controller = _construct(ControllerParams, _section(raw, "controller"), "controller")
    rbf = _construct(RbfConfig, _section(raw, "rbf"), "rbf")
    if not isinstance(rbf.p, int) or not 2 <= rbf.p <= 9:
        raise ScenarioError(f"rbf.p must be an integer in [2, 9], got {rbf.p!r}")
    if rbf.sigma_mm < 0:
        raise ScenarioError(f"rbf.sigma_mm must be >= 0 (0 = Eq. 25), got {rbf.sigma_mm}")

    eye_raw = dict(_section(raw, "eye"))
    if "trocar_mm" in eye_raw:
        eye_raw["trocar_mm"] = tuple(float(v) for v in eye_raw["trocar_mm"])
    eye = _construct(EyeParams, eye_raw, "eye")
    for name in ("radius_mm", "contact_stiffness_mN_per_mm",
                 "rotational_stiffness_mNmm_per_rad"):
        if not getattr(eye, name) > 0:
            raise ScenarioError(f"eye.{name} must be > 0, got {getattr(eye, name)}")
    for name in ("clearance_mm", "slip_force_mN", "creep_per_s",
                 "rotational_damping_mNmms_per_rad"):
        if getattr(eye, name) < 0:
            raise ScenarioError(f"eye.{name} must be >= 0, got {getattr(eye, name)}")
    # Every step divides by radius^2 (EyeParams.eye_stiffness_mN_per_mm): a radius that
    # is positive but tiny (1e-320) or huge (1e200) made each step raise, and a
    # re-simulation with it answer 500.
    try:
        stiffness_finite = bool(np.isfinite(eye.eye_stiffness_mN_per_mm))
    except ArithmeticError:
        stiffness_finite = False
    if not stiffness_finite:
        raise ScenarioError(f"eye.rotational_stiffness_mNmm_per_rad / eye.radius_mm^2 must "
                            f"be a finite number; eye.radius_mm {eye.radius_mm!r} is not "
                            f"a radius the twin can use")
    sensor = _construct(SensorParams, _section(raw, "sensor"), "sensor")
    if sensor.noise_mN < 0 or sensor.resolution_mN < 0:
        raise ScenarioError("sensor.noise_mN and sensor.resolution_mN must be >= 0")
    lag = float(robot.get("joint_lag_s", 0.0))
    if lag < 0:
        raise ScenarioError(f"robot.joint_lag_s must be >= 0, got {lag}")
    plant = PlantParams(eye=eye, sensor=sensor, joint_lag_s=lag)

    master_raw = _section(raw, "master")
    kind = master_raw.get("kind")
    if kind == "script":
        segments = tuple(_construct(Segment, s, "master.segments")
                         for s in master_raw.get("segments", []))
        if not segments:
            raise ScenarioError("master.segments must list at least one segment")
        for i, segment in enumerate(segments):
            if isinstance(segment.duration_s, bool) or \
                    not isinstance(segment.duration_s, int | float) or \
                    not 0 <= segment.duration_s < float("inf"):
                raise ScenarioError(f"master.segments[{i}].duration_s must be a finite "
                                    f"number of seconds >= 0, got {segment.duration_s!r}")
        master = MasterConfig(kind="script", segments=segments)
    elif kind == "sweep":
        theta = tuple(float(v) for v in master_raw["theta_rad_s"])
        if len(theta) != 2:
            raise ScenarioError("master.theta_rad_s must be two numbers")
        legs = int(master_raw.get("legs", 4))
        max_duration_s = float(master_raw.get("max_duration_s", 2000.0))
        if legs < 1 or not 0 < max_duration_s < float("inf"):
            raise ScenarioError("master.legs must be >= 1 and master.max_duration_s a "
                                "positive number of seconds")
        master = MasterConfig(kind="sweep", theta_rad_s=theta,  # type: ignore[arg-type]
                              legs=legs, max_duration_s=max_duration_s)
    else:
        raise ScenarioError(f"master.kind must be 'script' or 'sweep', got {kind!r}")

    events = []
    for ev in raw.get("events", []):
        ev = dict(ev)
        if ev.pop("kind", "eye-rotation") != "eye-rotation":
            raise ScenarioError("only events of kind 'eye-rotation' are supported")
        if "axis" in ev:
            ev["axis"] = tuple(float(v) for v in ev["axis"])
        events.append(_construct(EyeRotation, ev, "events"))
    run_ends_s = (sum(seg.duration_s for seg in master.segments) if kind == "script"
                  else master.max_duration_s)
    for i, event in enumerate(events):
        if event.start_s >= run_ends_s - TIME_TOLERANCE_S:
            raise ScenarioError(
                f"events[{i}] starts at {event.start_s:g} s, when the run has ended (the "
                f"master {'script' if kind == 'script' else 'sweep cap'} ends at "
                f"{run_ends_s:g} s of twin time)")

    return Scenario(
        name=str(raw.get("name", "custom")), description=str(raw.get("description", "")),
        step_s=step_s, seed=seed, initial_q_mm=initial_q, urdf=str(robot.get("urdf", "")),
        controller=controller, rbf=rbf, plant=plant, master=master, events=tuple(events),
        raw=raw,
    )
