"""Re-simulation: run a recorded session's operator inputs through the twin again,
with the recorded parameters (to check that the twin reproduces it) or with others
("what if beta had been lower?").

`prepare` checks a request and rebuilds the twin from the recording's metadata (a
`ResimSetup`); `resimulate` replays the records through the console's control cycle (a
`ResimResult`); `metrics` compares the two runs; `record_rerun` writes the re-run as a
session. `--strategy S` and controller keys in `--set` hold for the whole re-run; other
`--set` keys change the scenario. Errors: `ResimError`. Why and how: docs/modules.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from controller.cycle import twin_cycle
from controller.events import EventKind
from controller.metrics import summary_metrics
from controller.params import ControllerParams
from controller.safety import SafetyLimits
from controller.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    build_scenario,
    parse_override,
)
from controller.simulation import Sample, Simulation
from controller.step import OperatorCommand
from sessions.reader import (
    Session,
    SessionError,
    SessionReader,
    load_session,
    master_command,
    sample_from_dict,
)
from sessions.recording import SessionWriter, session_metadata
from sessions.snapshot import restore_state

_CONTROLLER_KEYS = {f.name for f in fields(ControllerParams)}


class ResimError(ValueError):
    """A re-simulation cannot be set up or run; the message, one line, names the
    problem."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(message.split()))


@dataclass
class ResimResult:
    """Original and re-run of one session.

    original: the recorded sample dicts; rerun: the re-run's samples, one per recorded
    sample (same step numbers), plus steps filled where the recording had dropped one.
    rerun_for_original[i]: index into rerun of the step matching original[i].
    identical: every recorded sample equals its re-run (exact float equality).
    first_difference: (index into original, key) of the first mismatch, or None.
    """

    scenario: Scenario
    seed: int
    original_params: ControllerParams
    params: ControllerParams
    changes: dict[str, Any]
    original: list[dict[str, Any]]
    rerun: list[Sample]
    rerun_for_original: list[int]
    original_times_s: list[float]
    filled_steps: int
    events_applied: list[dict[str, Any]]
    events_skipped: list[dict[str, Any]]
    rerun_events: dict[int, dict[str, Any]]
    identical: bool = False
    first_difference: tuple[int, str] | None = None
    notes: list[str] = field(default_factory=list)

    def force_overlay(self) -> dict[str, list[float]]:
        """Original and re-run |tau| (mN) against session time (s), sample by sample."""
        return {
            "time_s": list(self.original_times_s),
            "original_force_mN": [d["force_mN"]["norm"] for d in self.original],
            "rerun_force_mN": [self.rerun[i].tau_norm_mN for i in self.rerun_for_original],
        }


def _param_changes(data: dict[str, Any]) -> dict[str, Any]:
    """The changes of a "params" event: {"changes": {...}} (the console's loop) or bare."""
    if isinstance(data.get("changes"), dict):
        return dict(data["changes"])
    return {k: v for k, v in data.items() if k not in ("source", "params")}


def split_overrides(overrides: list[str]) -> tuple[dict[str, Any], list[tuple[str, Any]]]:
    """`key=value` texts -> (controller changes, scenario overrides). ResimError on a
    malformed one."""
    controller: dict[str, Any] = {}
    scenario: list[tuple[str, Any]] = []
    for text in overrides:
        try:
            key, value = parse_override(text)
        except ScenarioError as exc:
            raise ResimError(str(exc)) from exc
        bare = key.removeprefix("controller.")
        if bare in _CONTROLLER_KEYS:
            if isinstance(value, int) and not isinstance(value, bool) and \
                    isinstance(getattr(ControllerParams(), bare), float):
                value = float(value)
            controller[bare] = value
        else:
            scenario.append((key, value))
    return controller, scenario


def _values_equal(a: Any, b: Any) -> bool:
    """Bit-for-bit equality of JSON-like values: 0.0 unequal to -0.0, NaN equal to NaN
    (JSON keeps no NaN payload), True unequal to 1."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_values_equal(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return isinstance(a, bool) == isinstance(b, bool) and bool(a == b)


def first_difference(recorded: dict[str, Any], rerun: dict[str, Any]) -> str | None:
    """The first key whose value differs (exactly), or None."""
    for key in recorded.keys() | rerun.keys():
        if key not in recorded or key not in rerun or \
                not _values_equal(recorded[key], rerun[key]):
            return key
    return None


@dataclass(frozen=True)
class ResimSetup:
    """What a re-run starts from: the scenario (with the request's scenario overrides),
    the seed, the recorded parameters and the re-run's, and what the request changes
    (controller keys, the strategy among them, held for the whole re-run, and scenario
    keys)."""

    scenario: Scenario
    seed: int
    original_params: ControllerParams
    params: ControllerParams
    controller_changes: dict[str, Any]
    scenario_overrides: tuple[tuple[str, Any], ...]

    @property
    def changes(self) -> dict[str, Any]:
        return self.controller_changes | dict(self.scenario_overrides)


def prepare(metadata: dict[str, Any], where: str | Path, strategy: str | None = None,
            overrides: list[str] | None = None) -> ResimSetup:
    """Check a re-simulation request (a strategy and `key=value` overrides, as
    `rcm-console resim --strategy --set`) against a session's metadata and build what
    the re-run starts from; reads nothing but the metadata, so it is cheap. Raises
    ResimError naming a bad strategy, key or value, SessionError for metadata that
    lacks what a re-run needs (`where` names the file)."""
    controller_changes, scenario_overrides = split_overrides(list(overrides or []))
    if strategy is not None:
        controller_changes["strategy"] = strategy
    try:
        raw = apply_overrides(metadata["scenario_raw"], scenario_overrides)
        scenario = build_scenario(raw)
        SafetyLimits.from_scenario_raw(raw)  # the re-run's cycle clamps with these
        original_params = ControllerParams(**metadata["params"])
        params = original_params.updated(**controller_changes)
        seed = int(metadata["seed"])
    except KeyError as exc:
        raise SessionError(f"{where}: session metadata lacks {exc}") from exc
    except (ScenarioError, ValueError, TypeError) as exc:
        raise ResimError(str(exc)) from exc
    return ResimSetup(scenario, seed, original_params, params, controller_changes,
                      tuple(scenario_overrides))


def check_request(path: str | Path, strategy: str | None = None,
                  overrides: list[str] | None = None) -> ResimSetup:
    """`prepare` for the session file at `path`, reading only its metadata."""
    with SessionReader(path) as reader:
        return prepare(reader.metadata, path, strategy, overrides)


def resimulate(session: Session | str | Path, strategy: str | None = None,
               overrides: list[str] | None = None) -> ResimResult:
    """Re-run a session (a Session or a path) with an optional strategy and `key=value`
    overrides. Raises ResimError (bad override) or SessionError (bad file)."""
    if not isinstance(session, Session):
        session = load_session(session)
    meta = session.metadata
    setup = prepare(meta, session.path, strategy, overrides)
    scenario, params, seed = setup.scenario, setup.params, setup.seed
    sim = Simulation(scenario, params, seed)
    notes: list[str] = []
    if "initial_state" in meta:
        try:
            restore_state(sim, meta["initial_state"])
        except ValueError as exc:
            raise ResimError(f"{session.path}: {exc}") from exc
    elif session.samples and session.samples[0]["step"] != 0:
        notes.append(f"the recording starts at step {session.samples[0]['step']} without a "
                     "twin state snapshot: the re-run starts from the scenario's initial state")
        sim.step_index = session.samples[0]["step"]

    # A console recording says whether the emergency stop or the supervisor's trips held
    # the plant when it started (its "held" metadata).
    held_at_start = meta.get("held") or {}
    if not isinstance(held_at_start, dict):
        raise SessionError(f"{session.path}: session metadata 'held' is not an object")
    rerun = _Rerun(sim, set(setup.controller_changes), clamped=meta.get("source") != "run",
                   estopped=bool(held_at_start.get("estop")),
                   tripped=bool(held_at_start.get("trips")))
    for kind, index in session.order:
        if kind == "event":
            rerun.event(index, session.events[index])
        else:
            recorded = session.samples[index]
            step = int(recorded["step"])
            if step < sim.step_index:
                raise SessionError(f"{session.path}: sample of step {step} arrives after "
                                   f"step {sim.step_index - 1}; the recording is out of order")
            rerun.sample(step, master_command(recorded["master"]))

    result = ResimResult(scenario, seed, setup.original_params, params, setup.changes,
                         session.samples, rerun.samples, rerun.for_original,
                         session.sample_times_s, rerun.filled, rerun.applied, rerun.skipped,
                         rerun.events, notes=notes)
    result.identical = True
    for i, j in enumerate(rerun.for_original):
        key = first_difference(session.samples[i], rerun.samples[j].to_dict())
        if key is not None:
            result.identical = False
            result.first_difference = (i, key)
            break
    if rerun.filled:
        notes.append(f"{rerun.filled} steps the recording had dropped were driven by the last "
                     "known master command")
    return result


class _Rerun:
    """The re-run's twin and what the recording says holds it: each recorded event is
    re-applied by its kind's handler (HANDLERS), each recorded sample re-made."""

    def __init__(self, sim: Simulation, pinned: set[str], clamped: bool, estopped: bool,
                 tripped: bool) -> None:
        self.sim = sim
        self.pinned = pinned  # controller keys the request holds for the whole re-run
        # The console's control cycle on the re-run's twin. Its supervisor only clamps
        # (the trips come from the recording) and holds the twin, as the console's did,
        # while the recording says it was held. A headless run ("run") had no
        # supervisor: its steps are the Simulation's own (clamped False).
        self.cycle = twin_cycle(sim, trips=False)
        self.clamped = clamped
        self.estopped = estopped
        self.tripped = tripped  # the console's supervisor held the plant
        self.held_command = OperatorCommand.zero()
        self.samples: list[Sample] = []
        self.for_original: list[int] = []  # index into samples of each recorded one
        self.filled = 0  # steps the recording had dropped
        self.applied: list[dict[str, Any]] = []
        self.skipped: list[dict[str, Any]] = []
        # The events as they took effect in the re-run, by index into the session's
        # events (what a recording of the re-run holds): scripted ones kept, pinned
        # changes left out.
        self.events: dict[int, dict[str, Any]] = {}
        self._hold()

    def _hold(self) -> None:
        if self.estopped or self.tripped:
            self.cycle.supervisor.latch_estop()
        else:
            self.cycle.supervisor.release_estop()

    def _step(self, command: OperatorCommand) -> Sample:
        if not self.clamped and self.cycle.supervisor.motion_allowed:
            return self.sim.step(command)
        sample = self.cycle.step(command).sample
        assert sample is not None  # the twin gives a reading every step
        return sample

    def _advance_to(self, step: int) -> None:
        while self.sim.step_index < step:
            self.samples.append(self._step(self.held_command))
            self.filled += 1

    def sample(self, step: int, command: OperatorCommand) -> None:
        """Re-make a recorded sample of `step`, given `command`."""
        self._advance_to(step)
        self.held_command = command
        self.for_original.append(len(self.samples))
        self.samples.append(self._step(command))

    def event(self, index: int, event: dict[str, Any]) -> None:
        """Re-apply recorded event number `index` at its step."""
        self._advance_to(int(event["step"]))
        handler = self.HANDLERS.get(event["kind"])
        data = event.get("data") or {}
        if handler is None:  # a kind this version does not know
            self.skipped.append(event)
            return
        if data.get("scripted"):  # a scenario's own: in the scenario already
            self.skipped.append(event)
            self.events[index] = event
            return
        applied = handler(self, event, data)
        if applied is None:
            return
        self._hold()
        self.applied.append(applied)
        self.events[index] = applied

    # The handlers, one an event kind: each returns the event as applied, or None when
    # it was not (and then says why in `skipped`).

    def _params(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any] | None:
        recorded = _param_changes(data)
        changes = {k: v for k, v in recorded.items() if k not in self.pinned}
        if len(changes) < len(recorded):
            self.skipped.append(event)
        if not changes:
            return None
        try:
            self.sim.set_params(**changes)
        except (ValueError, TypeError) as exc:
            raise ResimError(f"recorded parameter change at step {event['step']} does "
                             f"not apply: {exc}") from exc
        return {**event, "data": {**data, "changes": changes,
                                  "params": self.sim.params.to_dict()}}

    def _strategy(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any] | None:
        if "strategy" in self.pinned:
            self.skipped.append(event)
            return None
        self.sim.set_params(strategy=data["strategy"])
        return event

    def _eye_rotation(self, event: dict[str, Any], data: dict[str, Any]
                      ) -> dict[str, Any] | None:
        self.sim.rotate_eye(float(data["angle_rad"]),
                            tuple(float(v) for v in data["axis"]),  # type: ignore[arg-type]
                            float(data["duration_s"]))
        return event

    def _master(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.held_command = master_command(data)
        return event

    def _estop(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.estopped = True
        return event

    def _estop_reset(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.estopped = self.tripped = False  # the operator's reset clears trips too
        return event

    def _safety_trip(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.tripped = True
        return event

    def _safety_reset(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.tripped = False
        return event

    def _reset(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.sim.reset()
        return event

    def _reset_learning(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        self.sim.reset_learning()
        return event

    def _noted(self, event: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        """Kept, nothing to re-run: the re-run's cycle clamps where the console's did
        (safety-clamp), a robot's link is not the twin's (plant-link), and no step is
        taken while paused (pause)."""
        return event

    HANDLERS: ClassVar[dict[str, Callable[[_Rerun, dict[str, Any], dict[str, Any]],
                                          dict[str, Any] | None]]] = {
        EventKind.PARAMS: _params, EventKind.STRATEGY: _strategy,
        EventKind.EYE_ROTATION: _eye_rotation, EventKind.MASTER: _master,
        EventKind.ESTOP: _estop, EventKind.ESTOP_RESET: _estop_reset,
        EventKind.SAFETY_TRIP: _safety_trip, EventKind.SAFETY_RESET: _safety_reset,
        EventKind.RESET: _reset, EventKind.RESET_LEARNING: _reset_learning,
        EventKind.SAFETY_CLAMP: _noted, EventKind.PLANT_LINK: _noted,
        EventKind.PAUSE: _noted,
    }


def metrics(result: ResimResult) -> dict[str, Any]:
    """{original, rerun} run metrics plus what changed and whether the re-run matches."""
    original_samples = [sample_from_dict(d) for d in result.original]
    rerun_samples = [result.rerun[i] for i in result.rerun_for_original]
    out: dict[str, Any] = {
        "original": summary_metrics(result.scenario, result.original_params.strategy,
                                       result.seed, original_samples) if original_samples
        else None,
        "rerun": summary_metrics(result.scenario, result.params.strategy, result.seed,
                                    rerun_samples) if rerun_samples else None,
        "changes": result.changes,
        "identical": result.identical,
        "first_difference": None if result.first_difference is None else {
            "sample": result.first_difference[0], "key": result.first_difference[1]},
        "filled_steps": result.filled_steps,
        "notes": result.notes,
    }
    return out


def record_rerun(result: ResimResult, path: str | Path, session: Session) -> None:
    """Write the re-run as a session of its own (source "resim"), with the events that
    were applied, stamped with the original's log times so both line up in a viewer."""
    metadata = session_metadata(result.scenario, result.params, result.seed, source="resim",
                                label=str(session.metadata.get("label", "")),
                                parent=session.path.name, changes=result.changes)
    if "initial_state" in session.metadata:
        metadata["initial_state"] = session.metadata["initial_state"]
    writer = SessionWriter(path, metadata)
    try:
        rerun_index = 0
        fallback_ns = time.time_ns()
        last_ns = session.sample_log_times_ns[0] if session.sample_log_times_ns else fallback_ns
        step_ns = round(result.scenario.step_s * 1e9)
        for kind, index in session.order:
            if kind == "event":
                if index in result.rerun_events:
                    writer.write_event(result.rerun_events[index], last_ns)
                continue
            target = result.rerun_for_original[index]
            while rerun_index < target:  # steps filled in for dropped samples
                last_ns = writer.write_sample(result.rerun[rerun_index].to_dict(),
                                              last_ns + step_ns)
                rerun_index += 1
            last_ns = writer.write_sample(result.rerun[rerun_index].to_dict(),
                                          session.sample_log_times_ns[index])
            rerun_index += 1
        writer.finish()
    except BaseException:
        writer.abandon()
        raise
