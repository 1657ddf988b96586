"""The real-time control loop: one thread that steps a plant at a fixed period.

`ControlLoop` runs one control cycle (controller.cycle) per period on the twin or a
robot's plant, and is the only code that touches the plant, the controller's state and
the supervisor. Requests (`set_params`, `set_master`, `rotate_eye`, `estop`,
`estop_reset`, ...) return a `Future` and apply between two steps; each `Sample` goes to
the sinks (`SampleSink`), each applied change to the event listeners (EVENT_KINDS).
`LoopSpec` is what a console's loop is built from; `paper_presets` the paper's master
presets. Why and how: docs/modules.md.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from controller.cycle import ControlCycle
from controller.master import Feedback, MasterScript, Segment, SweepOperator
from controller.params import ControllerParams
from controller.plant import Plant, PlantFactory, TwinPlant
from controller.runtime import ControllerRuntime, SimulationRuntime
from controller.safety import ResetRefusedError, SafetyLimits, Supervisor, Trip
from controller.sample_buffer import SampleBuffer
from controller.scenario import Scenario, load_scenario
from controller.simulation import Sample, Simulation
from controller.step import OperatorCommand
from controller.twin.plant import EyeRotation
from sessions.snapshot import copy_state

log = logging.getLogger(__name__)

EVENT_KINDS = ("params", "strategy", "master", "eye-rotation", "estop", "estop-reset",
               "reset", "reset-learning", "pause", "safety-trip", "safety-clamp",
               "safety-reset", "plant-link")

# The loop counts every period's error |period - nominal| in bins of this width (us), the
# last bin holding everything beyond (20 ms): exact percentiles over any run length.
PERIOD_ERROR_BIN_US = 10.0
PERIOD_ERROR_BINS = 2001

# The virtual master's bounds: a browser slider or a script must not command more.
MASTER_MAX_THETA_RAD_S = 0.5
MASTER_MAX_INSERTION_MM_S = 5.0

EventListener = Callable[[str, int, float, dict[str, Any]], None]


class SampleSink(Protocol):
    """Receives every sample on the loop thread; must return at once."""

    def sample(self, sample: Sample) -> None: ...


class CommandRejectedError(Exception):
    """A request that is valid but not allowed in the loop's current state."""


# ---- master presets ---------------------------------------------------------------

@dataclass(frozen=True)
class ScriptPreset:
    """A piecewise-constant master signal, its segments counted in steps of
    segment_step_s (the scenario's own step), played by twin time whatever the loop's
    period. events: eye rotations, start_s relative to the start of the preset."""

    name: str
    description: str
    segments: tuple[Segment, ...]
    segment_step_s: float
    events: tuple[EyeRotation, ...] = ()

    def start(self, t0_s: float) -> _ScriptRun:
        return _ScriptRun(self, t0_s)


@dataclass(frozen=True)
class SweepPreset:
    """Back and forth at theta_rad_s, reversing at a joint bound or a stall (Fig. 6-7),
    for `legs` legs or max_duration_s of twin time."""

    name: str
    description: str
    theta_rad_s: tuple[float, float]
    legs: int
    max_duration_s: float

    def start(self, t0_s: float) -> _SweepRun:
        return _SweepRun(self, t0_s)


class _ScriptRun:
    def __init__(self, preset: ScriptPreset, t0_s: float) -> None:
        self.preset = preset
        self.t0_s = t0_s
        self.script = MasterScript(list(preset.segments))
        self.pending_events = list(preset.events)

    def _script_step(self, t_s: float) -> int:
        # The small epsilon keeps t = k * step from landing in segment k - 1.
        return math.floor((t_s - self.t0_s) / self.preset.segment_step_s + 1e-6)

    def command(self, t_s: float) -> OperatorCommand:
        return self.script.command(self._script_step(t_s))

    def due_events(self, t_s: float) -> list[EyeRotation]:
        due = [e for e in self.pending_events if t_s - self.t0_s >= e.start_s - 1e-9]
        self.pending_events = [e for e in self.pending_events if e not in due]
        return due

    def observe(self, sample: Sample) -> None:
        pass

    def done(self, t_s: float) -> bool:
        return self.script.done(self._script_step(t_s)) and not self.pending_events


class _SweepRun:
    def __init__(self, preset: SweepPreset, t0_s: float) -> None:
        self.preset = preset
        self.t0_s = t0_s
        self.sweep = SweepOperator(preset.theta_rad_s, preset.legs)

    def command(self, t_s: float) -> OperatorCommand:
        return self.sweep.command()

    def due_events(self, t_s: float) -> list[EyeRotation]:
        return []

    def observe(self, sample: Sample) -> None:
        self.sweep.observe(Feedback(sample.at_limit, sample.theta_rate_rad_s))

    def done(self, t_s: float) -> bool:
        return self.sweep.done() or t_s - self.t0_s >= self.preset.max_duration_s


Preset = ScriptPreset | SweepPreset


def paper_presets(scenario: Scenario) -> dict[str, Preset]:
    """The paper's master signal set (Fig. 4-5) and sweep (Fig. 6-7) as presets.

    Each comes from the served scenario when its master is of that kind (so an edited
    scenario file plays its own script), else from the built-in phantom scenario.
    """
    script_source = scenario if scenario.master.kind == "script" else \
        load_scenario("phantom-master-slave")
    sweep_source = scenario if scenario.master.kind == "sweep" else \
        load_scenario("phantom-sweep")
    signal_set = ScriptPreset(
        name="signal-set",
        description=f"master signal set of {script_source.name}, with its eye rotations",
        segments=script_source.master.segments, segment_step_s=script_source.step_s,
        events=script_source.events)
    sweep_master = sweep_source.master
    sweep = SweepPreset(
        name="sweep", description=f"back-and-forth sweep of {sweep_source.name}",
        theta_rad_s=sweep_master.theta_rad_s, legs=sweep_master.legs,
        max_duration_s=sweep_master.max_steps * sweep_source.step_s)
    return {signal_set.name: signal_set, sweep.name: sweep}


# ---- status and statistics --------------------------------------------------------

@dataclass(frozen=True)
class Attachment:
    """Where an attached sink starts: the twin's state before its first step (a
    `sessions.snapshot.TwinState`; None on a robot), the parameters then in force, the
    index of that first step, and whether the emergency stop and which safety trips
    then hold the plant."""

    twin_state: Any
    params: ControllerParams
    step: int
    estop: bool = False
    trips: tuple[str, ...] = ()


@dataclass(frozen=True)
class LoopStatus:
    """What the operator has set, as of the last tick (immutable; replaced on change)."""

    params: ControllerParams
    master: OperatorCommand
    preset: str | None
    estop: bool
    paused: bool
    tripped: tuple[str, ...] = ()  # the supervisor's latched trip reasons


def command_dict(command: OperatorCommand) -> dict[str, float]:
    return {"theta1_rad_s": float(command.theta_rad_s[0]),
            "theta2_rad_s": float(command.theta_rad_s[1]),
            "insertion_mm_s": float(command.insertion_mm_s)}


class _Ring:
    """Fixed-size ring of floats, written by one thread, read by others (copies)."""

    def __init__(self, size: int) -> None:
        self.values = np.full(size, np.nan)
        self.count = 0

    def push(self, value: float) -> None:
        self.values[self.count % len(self.values)] = value
        self.count += 1

    def recent(self) -> np.ndarray:
        values = self.values.copy()
        return values[np.isfinite(values)]


# ---- the loop ---------------------------------------------------------------------

class ControlLoop:
    """Runs one control cycle every period on its own thread.

    simulation: the twin, stepped every `simulation.step_s` seconds; also the scenario,
    robot model and parameters the loop starts from. plant: drive this plant instead
    (a robot, server.robot.network_plant); the twin is then not stepped, `sim` is None and
    the controller's state lives in a `ControllerRuntime` of the loop's own.
    presets: named master presets the operator can play (see `paper_presets`).
    limits: the safety supervisor's (default: the scenario's [safety] table).
    spin_s: the thread sleeps until this long before each deadline and then waits
    actively (s). Waking from a sleep can take a large part of a millisecond (on this
    project's 2-core VMs: 56 us median, 1.2 ms at p99.9), which a 1 kHz loop cannot
    absorb; spinning costs the CPU it spins (all of one core when spin_s >= period).
    Use `start()`/`stop()` for the real-time thread; tests may instead call `tick()`
    directly, without the thread, for exact step-by-step control.

    For the twin, the controller's state is the Simulation's own (`SimulationRuntime`),
    so `sessions.snapshot.capture_state(loop.sim)` sees the loop's learning.
    """

    def __init__(self, simulation: Simulation, presets: dict[str, Preset] | None = None,
                 *, plant: Plant | None = None, limits: SafetyLimits | None = None,
                 spin_s: float = 0.0) -> None:
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin must be in [0, 1] s, got {spin_s}")
        self.scenario = simulation.scenario
        self.robot = simulation.robot
        self.sim: Simulation | None
        self.runtime: ControllerRuntime
        if plant is None:
            self.sim = simulation
            self.plant: Plant = TwinPlant(simulation)
            self.runtime = SimulationRuntime(simulation)
        else:
            self.sim = None
            self.plant = plant
            self.runtime = ControllerRuntime(simulation.robot, simulation.approximator,
                                             simulation.params, simulation.rcm_point_mm)
        self.period_s = float(self.plant.period_s)
        if limits is None:
            limits = SafetyLimits.from_scenario_raw(self.scenario.raw)
        self.supervisor = Supervisor(limits, self.robot.joint_lower_mm,
                                     self.robot.joint_upper_mm)
        self.cycle = ControlCycle(self.plant, self.runtime, self.supervisor)
        self._last_q_mm = np.asarray(simulation.plant_state.q_mm, dtype=float)
        self._link = (True, None) if plant is None else (False, None)
        self.presets = dict(presets or {})
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = \
            queue.SimpleQueue()
        self._sinks: tuple[SampleSink, ...] = ()
        self._listeners: tuple[EventListener, ...] = ()
        self._master = OperatorCommand.zero()
        self._preset_run: _ScriptRun | _SweepRun | None = None
        self._preset_name: str | None = None
        self._paused = False
        self.status = self._make_status()
        self._health = self.plant.health()
        self.latest: Sample | None = None
        # Statistics, written by the loop thread only.
        self.ticks = 0
        self.steps = 0
        self.overruns = 0
        self.sink_errors = 0
        self._tick_starts = _Ring(512)
        self._compute_s = _Ring(512)
        self._last_tick_start: float | None = None
        self._periods_s = _Ring(1000)
        self._period_errors = np.zeros(PERIOD_ERROR_BINS, dtype=np.int64)
        self.spin_s = float(spin_s)
        # Called on the loop's thread after every tick of the thread (paused or not),
        # within the tick's compute time; must return at once.
        self.after_tick: Callable[[], None] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

    # ---- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("control loop already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the plant (a network plant's socket)."""
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        # Whoever is still waiting for a change learns that it will never be applied.
        self._fail_pending(CommandRejectedError("the control loop has stopped"))
        self.plant.close()

    @property
    def plant_kind(self) -> str:
        return self.plant.kind

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        deadline = time.monotonic()
        clock = time.monotonic
        while not self._stop.is_set():
            delay = deadline - clock() - self.spin_s
            if delay > 0 and self._stop.wait(delay):
                break
            while clock() < deadline:
                pass  # the last spin_s: waking from a sleep can take a fraction of a period
            started = clock()
            try:
                self.tick(started)
                if self.after_tick is not None:
                    self.after_tick()
            except Exception:  # the loop must survive a bad tick
                log.exception("control loop tick failed")
            finished = time.monotonic()
            self._compute_s.push(finished - started)
            deadline += self.period_s
            if finished > deadline:
                self.overruns += 1
                missed = math.floor((finished - deadline) / self.period_s) + 1
                deadline += missed * self.period_s

    # ---- one tick --------------------------------------------------------------------

    def tick(self, now_s: float | None = None) -> Sample | None:
        """Apply queued changes, then (unless paused) run one cycle and publish it.
        Returns the sample, or None (paused, or the plant has given no reading yet)."""
        now_s = time.monotonic() if now_s is None else now_s
        if self._last_tick_start is not None:
            period = now_s - self._last_tick_start
            self._periods_s.push(period)
            error_bin = int(abs(period - self.period_s) * 1e6 / PERIOD_ERROR_BIN_US)
            self._period_errors[min(error_bin, len(self._period_errors) - 1)] += 1
        self._last_tick_start = now_s
        self._tick_starts.push(now_s)
        self.ticks += 1
        self._apply_requests()
        if self._paused:
            return None
        command = self._next_command()
        result = self.cycle.step(command)
        # Sinks and listeners see everything in step order: this step's trips and
        # clamps, its sample, then what holds from the next step on (the master zeroed
        # by a trip, the end of a preset, a link change), so that a recording can be
        # re-run record by record (sessions.resim).
        self._publish_safety(result.trips, result.sample, result.clamps_started,
                             result.clamp_detail)
        sample = result.sample
        if sample is not None:
            self.steps += 1
            self._last_q_mm = sample.q_mm
            self.latest = sample
            for sink in self._sinks:
                try:
                    sink.sample(sample)
                except Exception:  # one bad sink must not stop the others
                    self.sink_errors += 1
                    log.exception("sample sink %r failed", sink)
        self._after_step(result.trips, sample)
        return sample

    def _next_command(self) -> OperatorCommand:
        run = self._preset_run
        if run is None or not self.supervisor.motion_allowed:
            return self._master
        t_s = self.plant.t_s
        for event in run.due_events(t_s):
            if self.sim is not None:  # a robot's eye is real: a preset cannot turn it
                self._do_rotate_eye(event.angle_rad, event.axis, event.duration_s,
                                    f"preset:{self._preset_name}")
        command = run.command(t_s)
        if command_dict(command) != command_dict(self._master):
            self._master = command
            self.status = self._make_status()
        return command

    def _publish_safety(self, trips: tuple[Trip, ...], sample: Sample | None,
                        clamps_started: tuple[str, ...], clamp_detail: str) -> None:
        """Events for this cycle's trips and clamps, at the cycle's step (before its
        sample goes out)."""
        for trip in trips:
            described = trip.to_dict()
            self._emit("safety-trip", {"reason": trip.reason, "detail": trip.detail,
                                       "what": described["what"],
                                       "values": described["values"],
                                       "source": "supervisor"}, where=(trip.step, trip.t_s))
        if clamps_started and sample is not None:
            self._emit("safety-clamp", {"reasons": list(clamps_started),
                                        "detail": clamp_detail, "source": "supervisor"},
                       where=(sample.step, sample.t_s))

    def _after_step(self, trips: tuple[Trip, ...], sample: Sample | None) -> None:
        """What holds from the next step on, after this cycle's sample has gone out: a
        trip ends the preset and zeroes the master, as the emergency stop does; a preset
        that has played out ends; a change of the plant's link is told."""
        if trips:
            if self._preset_run is not None:
                self._end_preset("safety trip")
            self._master = OperatorCommand.zero()
        elif sample is not None and self._preset_run is not None:
            self._preset_run.observe(sample)
            if self._preset_run.done(self.plant.t_s):
                self._end_preset("finished")
        health = self.plant.health()
        link = (health.connected, health.robot_session)
        if link != self._link:
            self._link = link
            self._emit("plant-link", {"connected": health.connected,
                                      "detail": health.detail, "source": "plant"})
        if trips:
            self.status = self._make_status()
        self._health = health

    # ---- requests --------------------------------------------------------------------

    def submit(self, change: Callable[[], Any]) -> Future[Any]:
        """Queue `change` to run on the loop thread before the next step."""
        future: Future[Any] = Future()
        if self._closed:
            future.set_exception(CommandRejectedError("the control loop has stopped"))
        else:
            self._requests.put((change, future))
        return future

    def _apply_requests(self) -> None:
        while True:
            try:
                change, future = self._requests.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            failure: BaseException | None = None
            try:
                result = change()
            except (ValueError, CommandRejectedError) as exc:
                failure = exc
            except Exception as exc:  # report, keep the loop alive
                log.exception("applying an operator change failed")
                failure = exc
            # The status first: whoever waits on the future reads it as soon as it is set.
            self.status = self._make_status()
            self._health = self.plant.health()
            if failure is None:
                future.set_result(result)
            else:
                future.set_exception(failure)

    def _fail_pending(self, exc: Exception) -> None:
        while True:
            try:
                _, future = self._requests.get_nowait()
            except queue.Empty:
                return
            if future.set_running_or_notify_cancel():
                future.set_exception(exc)

    def _make_status(self) -> LoopStatus:
        supervisor = self.supervisor
        return LoopStatus(self.runtime.params, self._master, self._preset_name,
                          supervisor.estop, self._paused, tuple(supervisor.trips))

    @property
    def safety_state(self) -> dict[str, Any]:
        """The supervisor's state (`Supervisor.state_dict()`) with the plant's health, as
        of the last tick, under "plant" (built when read: any thread)."""
        return {**self.supervisor.state_dict(), "plant": self._health.to_dict()}

    def _where(self) -> tuple[int, float]:
        """(index, time) of the next step: where a change applied now takes effect."""
        return self.plant.step_index, float(self.plant.t_s)

    def _emit(self, kind: str, data: dict[str, Any],
              where: tuple[int, float] | None = None) -> dict[str, Any]:
        step, t_s = self._where() if where is None else where
        for listener in self._listeners:
            try:
                listener(kind, step, t_s, data)
            except Exception:  # a listener must not stop the loop
                log.exception("event listener %r failed on %s", listener, kind)
        return {"kind": kind, "step": step, "t_s": t_s, **data}

    def _require_motion_allowed(self) -> None:
        if self.supervisor.estop:
            raise CommandRejectedError("the emergency stop is latched; reset it first")
        if self.supervisor.trips:
            raise CommandRejectedError(
                "motion is stopped by the safety supervisor (" +
                ", ".join(self.supervisor.trips) + "); reset it first")
        health = self.plant.health()
        if not health.connected:
            raise CommandRejectedError(f"the plant is not connected: {health.detail}")

    def _require_twin(self, what: str) -> Simulation:
        if self.sim is None:
            raise CommandRejectedError(f"cannot {what}: this loop drives a robot "
                                       f"({self.plant.kind}), not the twin")
        return self.sim

    # Each public request below returns a Future; its `_do_*` body runs on the loop.

    def set_params(self, changes: dict[str, Any], source: str = "api") -> Future[Any]:
        """Partial controller parameter change (validated; nothing changes on error)."""
        return self.submit(lambda: self._do_set_params(dict(changes), source))

    def _do_set_params(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
        # No changes: nothing changes and no event is sent; the answer is as for any.
        old = self.runtime.params
        new = self.runtime.set_params(self._last_q_mm, **changes)
        if new.strategy != old.strategy:
            self._emit("strategy", {"strategy": new.strategy, "previous": old.strategy,
                                    "source": source})
        others = {k: v for k, v in changes.items() if k != "strategy"}
        result = {"params": new.to_dict()}
        if others:
            result = self._emit("params", {"changes": others, "params": new.to_dict(),
                                           "source": source})
        step, t_s = self._where()
        return {**result, "step": step, "t_s": t_s}

    def set_master(self, theta1_rad_s: float, theta2_rad_s: float, insertion_mm_s: float,
                   source: str = "api") -> Future[Any]:
        """Hold a virtual-master command (rad/s, rad/s, mm/s); ends any preset."""
        return self.submit(lambda: self._do_set_master(
            theta1_rad_s, theta2_rad_s, insertion_mm_s, source))

    def _do_set_master(self, theta1: float, theta2: float, insertion: float,
                       source: str) -> dict[str, Any]:
        values = {"theta1_rad_s": theta1, "theta2_rad_s": theta2,
                  "insertion_mm_s": insertion}
        for name, value in values.items():
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("theta1_rad_s", "theta2_rad_s"):
            if abs(values[name]) > MASTER_MAX_THETA_RAD_S:
                raise ValueError(f"{name} must be within +-{MASTER_MAX_THETA_RAD_S} rad/s, "
                                 f"got {values[name]!r}")
        if abs(insertion) > MASTER_MAX_INSERTION_MM_S:
            raise ValueError(f"insertion_mm_s must be within +-{MASTER_MAX_INSERTION_MM_S} "
                             f"mm/s, got {insertion!r}")
        moving = any(v != 0 for v in values.values())
        if moving:
            self._require_motion_allowed()
        if self._preset_run is not None:
            self._end_preset("replaced")
        self._master = OperatorCommand(np.array([float(theta1), float(theta2)]),
                                       float(insertion))
        return self._emit("master", {**command_dict(self._master), "source": source})

    def play_preset(self, name: str, source: str = "api") -> Future[Any]:
        """Start a named master preset now (replacing the held command)."""
        return self.submit(lambda: self._do_play_preset(name, source))

    def _do_play_preset(self, name: str, source: str) -> dict[str, Any]:
        if name not in self.presets:
            raise ValueError(f"unknown preset {name!r}; choose one of "
                             f"{', '.join(sorted(self.presets)) or '(none)'}")
        self._require_motion_allowed()
        if self._preset_run is not None:
            self._end_preset("replaced")
        self._preset_run = self.presets[name].start(float(self.plant.t_s))
        self._preset_name = name
        return self._emit("master", {**command_dict(self._master), "preset": name,
                                     "source": source})

    def _end_preset(self, why: str) -> None:
        name = self._preset_name
        self._preset_run = None
        self._preset_name = None
        self._master = OperatorCommand.zero()
        self._emit("master", {**command_dict(self._master), "preset_ended": name,
                              "reason": why, "source": "loop"})
        self.status = self._make_status()

    def rotate_eye(self, angle_rad: float, axis: tuple[float, float, float],
                   duration_s: float, source: str = "api") -> Future[Any]:
        """Turn the eye by angle_rad about axis (base frame) over duration_s, from now."""
        return self.submit(lambda: self._do_rotate_eye(angle_rad, axis, duration_s, source))

    def _do_rotate_eye(self, angle_rad: float, axis: tuple[float, float, float],
                       duration_s: float, source: str) -> dict[str, Any]:
        sim = self._require_twin("rotate the eye")
        axis = tuple(float(v) for v in axis)  # type: ignore[assignment]
        if len(axis) != 3:
            raise ValueError("eye rotation axis must have 3 components")
        event = sim.rotate_eye(float(angle_rad), axis, float(duration_s))
        return self._emit("eye-rotation", {"angle_rad": event.angle_rad,
                                           "axis": list(event.axis),
                                           "duration_s": event.duration_s,
                                           "source": source})

    def estop(self, source: str = "api") -> Future[Any]:
        """Latch the emergency stop: zero joint velocity, no learning, master zeroed."""
        return self.submit(lambda: self._do_estop(source))

    def _do_estop(self, source: str) -> dict[str, Any]:
        if self._preset_run is not None:
            self._end_preset("emergency stop")
        self._master = OperatorCommand.zero()
        if not self.supervisor.latch_estop():
            step, t_s = self._where()
            return {"kind": "estop", "step": step, "t_s": t_s, "already": True}
        return self._emit("estop", {"source": source})

    def estop_reset(self, source: str = "api") -> Future[Any]:
        """The operator's reset: release the emergency stop and clear the supervisor's
        latched trips. All or nothing: refused (CommandRejectedError) while a trip's
        cause persists."""
        return self.submit(lambda: self._do_estop_reset(source))

    def _do_estop_reset(self, source: str) -> dict[str, Any]:
        try:
            cleared = self.supervisor.reset()
        except ResetRefusedError as exc:
            raise CommandRejectedError(str(exc)) from exc
        result: dict[str, Any] | None = None
        if cleared:
            result = self._emit("safety-reset", {"cleared": cleared, "source": source})
        if self.supervisor.release_estop():
            result = self._emit("estop-reset", {"source": source})
        if result is None:
            step, t_s = self._where()
            return {"kind": "estop-reset", "step": step, "t_s": t_s, "already": True}
        return {**result, "cleared": cleared}

    def reset(self, source: str = "api") -> Future[Any]:
        """Back to the scenario's initial state (learning cleared, master zeroed).

        The emergency stop, if latched, stays latched.
        """
        return self.submit(lambda: self._do_reset(source))

    def _do_reset(self, source: str) -> dict[str, Any]:
        sim = self._require_twin("reset the twin (reset-learning clears W and b)")
        from_step, from_t = self._where()
        if self._preset_run is not None:
            self._end_preset("reset")
        self._master = OperatorCommand.zero()
        sim.reset()
        return self._emit("reset", {"from_step": from_step, "from_t_s": from_t,
                                    "source": source})

    def reset_learning(self, source: str = "api") -> Future[Any]:
        """W and b back to zero."""
        return self.submit(lambda: self._do_reset_learning(source))

    def _do_reset_learning(self, source: str) -> dict[str, Any]:
        self.runtime.reset_learning()
        return self._emit("reset-learning", {"source": source})

    def set_paused(self, paused: bool, source: str = "api") -> Future[Any]:
        """Pause (the twin stops stepping; changes are still applied) or resume."""
        return self.submit(lambda: self._do_set_paused(bool(paused), source))

    def _do_set_paused(self, paused: bool, source: str) -> dict[str, Any]:
        if paused == self._paused:
            step, t_s = self._where()
            return {"kind": "pause", "step": step, "t_s": t_s, "paused": paused,
                    "already": True}
        if paused:
            self._require_twin("pause (a robot's time does not stop; use the emergency "
                               "stop)")
        self._paused = paused
        return self._emit("pause", {"paused": paused, "source": source})

    # ---- sinks and listeners (copy-on-write: the loop iterates without a lock) -------

    def add_sink(self, sink: SampleSink) -> None:
        self._sinks = (*self._sinks, sink)

    def remove_sink(self, sink: SampleSink) -> None:
        self._sinks = tuple(s for s in self._sinks if s is not sink)

    def subscribe(self, name: str, maxlen: int = 256) -> SampleBuffer[Sample]:
        """A new drop-oldest buffer that receives every sample from now on."""
        buffer: SampleBuffer[Sample] = SampleBuffer(name, maxlen)
        self.add_sink(buffer)
        return buffer

    def attach(self, sink: SampleSink, listener: EventListener) -> Future[Attachment]:
        """Connect `sink` and `listener` between two steps and return, in the same
        request, what the first step they see starts from (a recorder needs both: no
        step may fall between the snapshot and the first recorded sample). Runs at once
        when the loop's thread is not running (as at shutdown)."""
        def plug_in() -> Attachment:
            attachment = self.capture()
            self.add_sink(sink)
            self.add_event_listener(listener)
            return attachment

        return self._now_or_on_loop(plug_in)

    def capture(self) -> Attachment:
        """What the next step starts from (call on the loop thread, between steps)."""
        return Attachment(None if self.sim is None else copy_state(self.sim),
                          self.runtime.params, self.plant.step_index,
                          self.supervisor.estop, tuple(self.supervisor.trips))

    def detach(self, sink: SampleSink, listener: EventListener) -> Future[None]:
        """Disconnect what `attach` connected, between two steps."""
        def unplug() -> None:
            self.remove_sink(sink)
            self.remove_event_listener(listener)

        return self._now_or_on_loop(unplug)

    def _now_or_on_loop(self, change: Callable[[], Any]) -> Future[Any]:
        if self.running:
            return self.submit(change)
        future: Future[Any] = Future()
        future.set_result(change())
        return future

    def add_event_listener(self, listener: EventListener) -> None:
        self._listeners = (*self._listeners, listener)

    def remove_event_listener(self, listener: EventListener) -> None:
        self._listeners = tuple(li for li in self._listeners if li != listener)

    # ---- reading (any thread) --------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Loop timing and fan-out statistics (ms, Hz, counts)."""
        periods = self._periods_s.recent()
        compute = self._compute_s.recent()
        starts = self._tick_starts.recent()
        rate = 0.0
        if len(starts) > 1:
            span = float(starts.max() - starts.min())
            rate = (len(starts) - 1) / span if span > 0 else 0.0

        def percentile_ms(values: np.ndarray, q: float) -> float | None:
            return float(np.percentile(values, q) * 1000.0) if len(values) else None

        return {
            "period_s": self.period_s,
            "rate_hz": rate,
            "period_p50_ms": percentile_ms(periods, 50),
            "period_p99_ms": percentile_ms(periods, 99),
            "compute_p99_ms": percentile_ms(compute, 99),
            "overruns": self.overruns,
            "ticks": self.ticks,
            "steps": self.steps,
            "sink_errors": self.sink_errors,
            "dropped": {getattr(s, "name", type(s).__name__): int(getattr(s, "dropped", 0))
                        for s in self._sinks},
        }

    def timing(self) -> dict[str, Any]:
        """Counters since the start, for measuring a stretch of the loop (take two and
        subtract): ticks, overruns and `period_error_counts`, the number of periods
        whose error fell in each PERIOD_ERROR_BIN_US-wide bin."""
        return {"ticks": self.ticks, "overruns": self.overruns,
                "period_error_counts": self._period_errors.copy()}

    def state_dict(self, sample: Sample | None = None) -> dict[str, Any] | None:
        """The console's state (see `console_state`) for `sample`, the latest unless
        given. None before the first step."""
        sample = self.latest if sample is None else sample
        if sample is None:
            return None
        return console_state(sample, self.status, self.stats(), self.safety_state)


def console_state(sample: Sample, status: LoopStatus, stats: dict[str, Any],
                  safety: dict[str, Any]) -> dict[str, Any]:
    """The console's state: the sample as `Sample.to_dict()` plus estop, paused, params,
    the held master command, the preset, loop stats and `safety` (the supervisor's
    state, `Supervisor.state_dict()`, with the plant's health under "plant")."""
    return {
        **sample.to_dict(),
        "estop": status.estop,
        "paused": status.paused,
        "params": status.params.to_dict(),
        "master_command": command_dict(status.master),
        "preset": status.preset,
        "loop": stats,
        "safety": safety,
    }


@dataclass(frozen=True)
class LoopSpec:
    """What a console's loop is built from, in this process or in another one (it is
    picklable). scenario: the live scenario, whose step is the loop's period.
    presets: the master presets. robot: builds the plant to drive instead of the twin
    (a robot: `server.robot.network_plant.RobotLink`). spin_s: see `ControlLoop`."""

    scenario: Scenario
    presets: dict[str, Preset]
    robot: PlantFactory | None = None
    spin_s: float = 0.0

    @property
    def plant_kind(self) -> str:
        return "twin" if self.robot is None else self.robot.kind

    def build(self) -> ControlLoop:
        simulation = Simulation.from_scenario(self.scenario)
        plant = None if self.robot is None else self.robot.build(self.scenario)
        return ControlLoop(simulation, self.presets, plant=plant, spin_s=self.spin_s)
