"""The real-time control loop: one thread that steps a plant at a fixed period.

`ControlLoop` runs one control cycle (controller.cycle) per period on the twin or a
robot's plant, and is the only code that touches the plant, the controller's state and
the supervisor. Requests (controller.requests, through `request`) return a `Future`
and apply between two steps; each `Sample` goes to the sinks (`SampleSink`), each
applied change to the event listeners (controller.events EventKind).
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
from typing import Any, ClassVar, Protocol

import numpy as np

from controller import kernels
from controller.cycle import ControlCycle
from controller.events import EventKind
from controller.params import ControllerParams
from controller.plant import PacingPlant, Plant, PlantFactory, TwinPlant
from controller.requests import (
    EStop,
    EStopReset,
    Pause,
    PlayPreset,
    Request,
    Reset,
    ResetLearning,
    Resume,
    RotateEye,
    SetMaster,
    SetParams,
)
from controller.runtime import ControllerRuntime, SimulationRuntime
from controller.safety import ResetRefusedError, SafetyLimits, Supervisor, Trip
from controller.sample_buffer import SampleBuffer
from controller.scenario import Scenario
from controller.simulation import Sample, Simulation
from controller.step import OperatorCommand
from server.runtime.presets import Preset, PresetRun
from sessions.snapshot import copy_state

log = logging.getLogger(__name__)

# The loop counts every period's error |period - nominal| in bins of this width (us), the
# last bin holding everything beyond (20 ms): exact percentiles over any run length.
PERIOD_ERROR_BIN_US = 10.0
PERIOD_ERROR_BINS = 2001

# A loop paced by its robot (a `PacingPlant` whose `paces` holds) waits for the robot's
# next reading from PACED_MIN_GAP_PERIODS after its last tick's start (a robot that
# floods readings gets at most one tick per reading and per this gap) until
# PACED_GRACE_PERIODS after its deadline (then it ticks without one), in periods.
PACED_MIN_GAP_PERIODS = 0.5
PACED_GRACE_PERIODS = 0.5

EventListener = Callable[[str, int, float, dict[str, Any]], None]


class SampleSink(Protocol):
    """Receives every sample on the loop thread; must return at once."""

    def sample(self, sample: Sample) -> None: ...


class CommandRejectedError(Exception):
    """A request that is valid but not allowed in the loop's current state."""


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

    The thread ticks on its own clock, one period after the last deadline, unless the
    plant is a `PacingPlant` that `paces` (a robot stepping at the loop's period): then
    a tick starts as soon as the robot's reading is in and answers it, the next
    deadline is one period after that, and with no reading by PACED_GRACE_PERIODS after
    the deadline the loop ticks all the same (the watchdog, heartbeats, e-stop and the
    no-link state go on as on its own clock). spin_s then applies to that wait.

    For the twin, the controller's state is the Simulation's own (`SimulationRuntime`),
    so `sessions.snapshot.capture_state(loop.sim)` sees the loop's learning.
    """

    def __init__(self, simulation: Simulation, presets: dict[str, Preset] | None = None,
                 *, plant: Plant | None = None, limits: SafetyLimits | None = None,
                 spin_s: float = 0.0) -> None:
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin must be in [0, 1] s, got {spin_s}")
        # Numba's import and the compiled step (about a second) now, not in a period.
        kernels.prepare()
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
        self._pacer = self.plant if isinstance(self.plant, PacingPlant) else None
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
        self._preset_run: PresetRun | None = None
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
            pacer = self._pacer
            if pacer is not None and pacer.paces:
                if self._wait_for_reading(pacer, deadline):
                    deadline = clock()  # the robot's phase from now on
            else:
                self._sleep_until(deadline)
            if self._stop.is_set():
                break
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

    def _sleep_until(self, t_s: float) -> None:
        """Sleep until spin_s before t_s (or the stop), then wait actively: waking from
        a sleep can take a fraction of a period."""
        clock = time.monotonic
        delay = t_s - clock() - self.spin_s
        if delay > 0 and self._stop.wait(delay):
            return
        while clock() < t_s:
            pass

    def _wait_for_reading(self, plant: PacingPlant, deadline: float) -> bool:
        """Wait for the robot's next reading from PACED_MIN_GAP_PERIODS after the last
        tick's start until PACED_GRACE_PERIODS after `deadline` (or the stop), on the
        socket, then for the last spin_s polling it; True if the reading is in."""
        last = self._last_tick_start
        if last is not None:
            self._sleep_until(last + PACED_MIN_GAP_PERIODS * self.period_s)
        latest = deadline + PACED_GRACE_PERIODS * self.period_s
        while not self._stop.is_set():
            remaining = latest - time.monotonic()
            if plant.wait_for_reading(max(0.0, remaining - self.spin_s)):
                return True
            if remaining <= 0:
                return False
        return False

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
                self._rotate_eye(RotateEye(event.angle_rad, event.axis, event.duration_s,
                                           source=f"preset:{self._preset_name}"))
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
            self._emit(EventKind.SAFETY_TRIP, {"reason": trip.reason, "detail": trip.detail,
                                       "what": described["what"],
                                       "values": described["values"],
                                       "source": "supervisor"}, where=(trip.step, trip.t_s))
        if clamps_started and sample is not None:
            self._emit(EventKind.SAFETY_CLAMP, {"reasons": list(clamps_started),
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
            self._emit(EventKind.PLANT_LINK, {"connected": health.connected,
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

    def _emit(self, kind: EventKind, data: dict[str, Any],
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

    def request(self, request: Request) -> Future[Any]:
        """Apply an operator request before the next step (its handler in HANDLERS);
        a bad value (ValueError) or a refusal (CommandRejectedError) changes nothing."""
        handler = self.HANDLERS.get(type(request))
        if handler is None:
            future: Future[Any] = Future()
            future.set_exception(ValueError(f"unknown loop request {request!r}"))
            return future

        def apply() -> dict[str, Any]:
            request.check()
            return handler(self, request)

        return self.submit(apply)

    # The handlers, one a request: each runs on the loop thread, between two steps.

    def _set_params(self, request: SetParams) -> dict[str, Any]:
        # No changes: nothing changes and no event is sent; the answer is as for any.
        changes, source = dict(request.changes), request.source
        old = self.runtime.params
        new = self.runtime.set_params(self._last_q_mm, **changes)
        if new.strategy != old.strategy:
            self._emit(EventKind.STRATEGY, {"strategy": new.strategy,
                                            "previous": old.strategy, "source": source})
        others = {k: v for k, v in changes.items() if k != "strategy"}
        result = {"params": new.to_dict()}
        if others:
            result = self._emit(EventKind.PARAMS, {"changes": others,
                                                   "params": new.to_dict(),
                                                   "source": source})
        step, t_s = self._where()
        return {**result, "step": step, "t_s": t_s}

    def _set_master(self, request: SetMaster) -> dict[str, Any]:
        """Hold a virtual-master command (rad/s, rad/s, mm/s); ends any preset."""
        if request.moves():
            self._require_motion_allowed()
        if self._preset_run is not None:
            self._end_preset("replaced")
        self._master = OperatorCommand(
            np.array([float(request.theta1_rad_s), float(request.theta2_rad_s)]),
            float(request.insertion_mm_s))
        return self._emit(EventKind.MASTER, {**command_dict(self._master),
                                             "source": request.source})

    def _play_preset(self, request: PlayPreset) -> dict[str, Any]:
        """Start a named master preset now (replacing the held command)."""
        name = request.name
        if name not in self.presets:
            raise ValueError(f"unknown preset {name!r}; choose one of "
                             f"{', '.join(sorted(self.presets)) or '(none)'}")
        self._require_motion_allowed()
        if self._preset_run is not None:
            self._end_preset("replaced")
        self._preset_run = self.presets[name].start(float(self.plant.t_s))
        self._preset_name = name
        return self._emit(EventKind.MASTER, {**command_dict(self._master), "preset": name,
                                             "source": request.source})

    def _end_preset(self, why: str) -> None:
        name = self._preset_name
        self._preset_run = None
        self._preset_name = None
        self._master = OperatorCommand.zero()
        self._emit(EventKind.MASTER, {**command_dict(self._master), "preset_ended": name,
                                      "reason": why, "source": "loop"})
        self.status = self._make_status()

    def _rotate_eye(self, request: RotateEye) -> dict[str, Any]:
        """Turn the eye by angle_rad about axis (base frame) over duration_s, from now."""
        sim = self._require_twin("rotate the eye")
        event = sim.rotate_eye(float(request.angle_rad),
                               tuple(float(v) for v in request.axis),  # type: ignore[arg-type]
                               float(request.duration_s))
        return self._emit(EventKind.EYE_ROTATION, {"angle_rad": event.angle_rad,
                                                   "axis": list(event.axis),
                                                   "duration_s": event.duration_s,
                                                   "source": request.source})

    def _estop(self, request: EStop) -> dict[str, Any]:
        """Latch the emergency stop: zero joint velocity, no learning, master zeroed."""
        if self._preset_run is not None:
            self._end_preset("emergency stop")
        self._master = OperatorCommand.zero()
        if not self.supervisor.latch_estop():
            return self._unchanged(EventKind.ESTOP)
        return self._emit(EventKind.ESTOP, {"source": request.source})

    def _estop_reset(self, request: EStopReset) -> dict[str, Any]:
        """The operator's reset: release the emergency stop and clear the supervisor's
        latched trips. All or nothing: refused while a trip's cause persists."""
        try:
            cleared = self.supervisor.reset()
        except ResetRefusedError as exc:
            raise CommandRejectedError(str(exc)) from exc
        result: dict[str, Any] | None = None
        if cleared:
            result = self._emit(EventKind.SAFETY_RESET, {"cleared": cleared,
                                                         "source": request.source})
        if self.supervisor.release_estop():
            result = self._emit(EventKind.ESTOP_RESET, {"source": request.source})
        if result is None:
            return self._unchanged(EventKind.ESTOP_RESET)
        return {**result, "cleared": cleared}

    def _reset(self, request: Reset) -> dict[str, Any]:
        """Back to the scenario's initial state (learning cleared, master zeroed); a
        latched emergency stop stays latched."""
        sim = self._require_twin("reset the twin (reset-learning clears W and b)")
        from_step, from_t = self._where()
        if self._preset_run is not None:
            self._end_preset("reset")
        self._master = OperatorCommand.zero()
        sim.reset()
        return self._emit(EventKind.RESET, {"from_step": from_step, "from_t_s": from_t,
                                            "source": request.source})

    def _reset_learning(self, request: ResetLearning) -> dict[str, Any]:
        """W and b back to zero."""
        self.runtime.reset_learning()
        return self._emit(EventKind.RESET_LEARNING, {"source": request.source})

    def _pause(self, request: Pause | Resume) -> dict[str, Any]:
        """Pause (the twin stops stepping; changes are still applied) or resume."""
        paused = isinstance(request, Pause)
        if paused == self._paused:
            return {**self._unchanged(EventKind.PAUSE), "paused": paused}
        if paused:
            self._require_twin("pause (a robot's time does not stop; use the emergency "
                               "stop)")
        self._paused = paused
        return self._emit(EventKind.PAUSE, {"paused": paused, "source": request.source})

    def _unchanged(self, kind: EventKind) -> dict[str, Any]:
        """The answer to a request that found its change already made (no event)."""
        step, t_s = self._where()
        return {"kind": kind.value, "step": step, "t_s": t_s, "already": True}

    HANDLERS: ClassVar[dict[type[Request], Callable[[ControlLoop, Any], dict[str, Any]]]] = {
        SetParams: _set_params, SetMaster: _set_master, PlayPreset: _play_preset,
        RotateEye: _rotate_eye, EStop: _estop, EStopReset: _estop_reset, Reset: _reset,
        ResetLearning: _reset_learning, Pause: _pause, Resume: _pause,
    }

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


def console_state(sample: Sample | dict[str, Any], status: LoopStatus,
                  stats: dict[str, Any], safety: dict[str, Any],
                  replayed_params: dict[str, Any] | None = None) -> dict[str, Any]:
    """The console's state, as the stream sends it: the sample as `Sample.to_dict()`
    plus estop, paused, params, the held master command, the preset, loop stats and
    `safety` (the supervisor's state, `Supervisor.state_dict()`, with the plant's health
    under "plant"). For a replayed sample (a dict, with the parameters recorded with
    it) the parameters and command are the recording's, the rest is live."""
    replayed = replayed_params is not None
    values = sample if isinstance(sample, dict) else sample.to_dict()
    return {
        **values,
        "estop": status.estop,
        "paused": status.paused,
        "params": replayed_params if replayed else status.params.to_dict(),
        "master_command": values["master"] if replayed else command_dict(status.master),
        "preset": None if replayed else status.preset,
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
