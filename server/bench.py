"""Measurements behind `rcm-console bench`: the controller step (compiled and on numpy,
`controller.kernels`), the twin step, MCAP writing, the headless run and the full live
loop at 1 kHz.

Every measurement returns plain numbers (microseconds, fractions, ratios). The
reference steps below are plain numpy transcriptions of the paper's equations and of the
twin's model, kept so the optimised `controller.step.controller_step` and the twin's
`observe` + `advance` can be checked against them (tests do) and timed beside them.
The live loop's and the viewers' imports are made where they run: each viewer is a
spawned process that imports this module, and the web app's imports take 4.6 s (see
`server.cli`).
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import multiprocessing.process
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from controller import kernels
from controller.forces import human_caused_rates, sensor_rotation
from controller.kinematics import HpsmKinematics
from controller.metrics import run_metrics
from controller.params import ControllerParams
from controller.rbf import RbfApproximator
from controller.requests import PlayPreset
from controller.scenario import load_scenario
from controller.simulation import Simulation, run_scenario
from controller.step import LearningState, OperatorCommand, controller_step, rcm_depth
from controller.twin.eye import EyeState
from controller.twin.plant import PlantParams, PlantState, advance, observe
from server.runtime.loop import PERIOD_ERROR_BIN_US

LOOP_PERIOD_S = 0.001
# How long the viewers' processes may take to start and read their first messages (s):
# this, and more for each viewer (on a loaded machine five took over a minute).
VIEWER_START_TIMEOUT_S = 60.0
VIEWER_START_EXTRA_S = 20.0


def time_calls_us(call: Callable[[], Any], count: int, warmup: int = 50) -> np.ndarray:
    """Wall time of each of `count` calls, in microseconds."""
    for _ in range(warmup):
        call()
    times = np.empty(count)
    clock = time.perf_counter
    for i in range(count):
        start = clock()
        call()
        times[i] = clock() - start
    return times * 1e6


# ---- the reference step -----------------------------------------------------------

def reference_adaptive_step(params: ControllerParams, robot: HpsmKinematics,
                            centres_mm: np.ndarray, sigma_mm: float, state: LearningState,
                            q_mm: np.ndarray, tau_abc_mN: np.ndarray,
                            command: OperatorCommand, step_s: float,
                            rcm_point_mm: np.ndarray) -> tuple[np.ndarray, LearningState]:
    """The adaptive step written equation by equation (Eq. 1-3, 12, 23), with the
    paper's generalised inverse and explicit loops over i and j. Slow on purpose."""
    theta = robot.angles(q_mm)
    rotation = sensor_rotation(theta)                                   # Eq. 2
    tau_xyz = np.linalg.inv(rotation) @ tau_abc_mN                      # Eq. 1
    tau_norm = math.sqrt(sum(t * t for t in tau_abc_mN))
    jac = robot.jacobian(q_mm, rcm_depth(robot, q_mm, rcm_point_mm))
    jac_inv = np.linalg.pinv(jac)                                       # Eq. 4's dagger
    features = np.exp(-np.sum((q_mm - centres_mm) ** 2, axis=1) / sigma_mm**2)  # Eq. 12

    rate = np.asarray(command.theta_rad_s, dtype=float)
    rotating = float(np.linalg.norm(rate)) > params.rotation_deadband_rad_s
    learn = False
    if rotating and tau_norm > params.beta_mN:
        learn = True
    elif not rotating and tau_norm > params.beta_mN + params.c_mN:
        learn = True
        rate = human_caused_rates(tau_xyz, params.thetadot_max_rad_s)  # Eq. 3
    weights, bias = state.weights.copy(), state.bias.copy()
    if learn:
        for i in range(2):                                              # Eq. 23
            for j in range(5):
                common = (params.l_r * params.lr_unit_mm_per_mN_rad2 * step_s
                          * (tau_abc_mN @ rotation @ jac[0:3, j]) * rate[i])
                weights[j, i, :] += common * features
                bias[j, i] += common
    kappa = np.einsum("jik,k->ji", weights, features) + bias           # Eq. 12
    qdot = (jac_inv[:, 3:5] + kappa) @ rate
    qdot = qdot + jac_inv @ np.concatenate([jac[:3, 4] * command.insertion_mm_s, [0, 0]])
    return qdot, LearningState(weights, bias)


@dataclass
class StepBench:
    """One adaptive step with learning on every call (beta = 0, rotating), k = p^5."""

    params: ControllerParams
    robot: HpsmKinematics
    rbf: RbfApproximator
    state: LearningState
    q_mm: np.ndarray
    tau_abc_mN: np.ndarray
    command: OperatorCommand
    rcm_point_mm: np.ndarray
    step_s: float = LOOP_PERIOD_S

    @classmethod
    def create(cls) -> StepBench:
        robot = HpsmKinematics()
        rbf = RbfApproximator.on_grid(robot.joint_lower_mm, robot.joint_upper_mm, 5, 15.2)
        q = np.array([1.0, 0.5, 2.0, 1.2, 0.3])
        params = ControllerParams(strategy="adaptive", beta_mN=0.0, l_r=1.0)
        return cls(params, robot, rbf, LearningState.zeros(rbf.n_centres), q,
                   np.array([120.0, -60.0, 15.0]),
                   OperatorCommand(np.array([0.05, 0.02]), 0.1),
                   robot.point_on_axis(q, params.rcm_depth_mm))

    def optimised(self) -> None:
        out = controller_step(self.params, self.robot, self.rbf, self.state, self.q_mm,
                              self.tau_abc_mN, self.command, self.step_s, self.rcm_point_mm)
        self.state = out.state

    def reference(self) -> None:
        _, self.state = reference_adaptive_step(
            self.params, self.robot, self.rbf.centres(), self.rbf.sigma_mm, self.state,
            self.q_mm, self.tau_abc_mN, self.command, self.step_s, self.rcm_point_mm)


def controller_step_us(count: int, choices: Sequence[str],
                       rounds: int = 3) -> dict[str, np.ndarray]:
    """StepBench.optimised's wall time per call (count calls) on each of
    controller.kernels's `choices`, alternating in `rounds` rounds: the machine's load
    moves between them."""
    times: dict[str, list[np.ndarray]] = {choice: [] for choice in choices}
    for _ in range(rounds):
        for choice in choices:
            with kernels.using(choice):
                times[choice].append(time_calls_us(StepBench.create().optimised,
                                                   max(count // rounds, 1)))
    return {choice: np.concatenate(parts) for choice, parts in times.items()}


# ---- the twin, MCAP and headless ----------------------------------------------------

TWIN_QDOT_MM_S = (-0.1, -0.1, -0.25, -0.25, 0.0)


def twin_step_us(count: int) -> np.ndarray:
    """observe + advance of the phantom twin with a constant rotation command."""
    sim = Simulation.from_scenario(load_scenario("phantom-sweep"), "fixed")
    qdot = np.array(TWIN_QDOT_MM_S)
    state = sim.plant_state

    def step() -> None:
        nonlocal state
        contact, _ = observe(sim.scenario.plant, sim.robot, state, [], sim.step_s, sim.rng)
        state = advance(sim.scenario.plant, sim.robot, state, contact, qdot, sim.step_s)
        if np.any(state.at_limit):
            state = sim.plant_state

    return time_calls_us(step, count)


# ---- the reference twin step --------------------------------------------------------

@dataclass(frozen=True)
class ReferenceTwinStep:
    """What reference_twin_step gives: the state after the step, the sensor reading
    (mN) and the contact: force on the tool (mN), trocar centre (mm), RCM error (mm) and
    the eye's orientation."""

    state: PlantState
    reading_mN: np.ndarray
    force_mN: np.ndarray
    trocar_mm: np.ndarray
    offset_mm: float
    eye_rotation: np.ndarray


def reference_twin_step(plant: PlantParams, robot: HpsmKinematics, state: PlantState,
                        disturbance_rotvec: np.ndarray, qdot_cmd_mm_s: np.ndarray,
                        step_s: float, rng: np.random.Generator) -> ReferenceTwinStep:
    """observe + advance written with numpy arrays, as controller.twin.eye's and
    controller.twin.plant's docstrings state the model (implicit Euler on the eye's
    yield, slip at breakaway, creep; R tau_xyz + noise, quantised; joints integrated,
    the step shortened as a whole at a bound). Slow on purpose."""
    eye, sensor = plant.eye, plant.sensor
    gimbal_a, axis = robot.tool_axis(state.q_mm)

    def lateral(vector: np.ndarray) -> np.ndarray:
        return vector - (vector @ axis) * axis

    def rotvec_moving(radius: np.ndarray, displacement: np.ndarray) -> np.ndarray:
        return np.cross(radius, displacement) / (radius @ radius)

    disturbance = pin.exp3(disturbance_rotvec)
    slip = state.eye.slip_rotvec
    radius = pin.exp3(slip) @ disturbance @ (np.asarray(eye.trocar_mm) - eye.centre_mm)
    rest = eye.centre_mm + radius
    offset = lateral(rest - gimbal_a)
    damping = eye.eye_damping_mNs_per_mm / step_s
    spring = damping + eye.eye_stiffness_mN_per_mm
    k_contact = eye.contact_stiffness_mN_per_mm
    rhs = spring * offset + damping * lateral(state.eye.yield_mm)
    rhs_norm = float(np.linalg.norm(rhs))
    if rhs_norm <= spring * eye.clearance_mm:
        yield_mm, force = rhs / spring - offset, np.zeros(3)
    else:
        unit = rhs / rhs_norm
        force_norm = k_contact * (rhs_norm - spring * eye.clearance_mm) / (spring + k_contact)
        if 0.0 < eye.slip_force_mN < force_norm:
            slide = (-(force_norm - eye.slip_force_mN) * (spring + k_contact)
                     / (k_contact * spring)) * unit
            slip = slip + rotvec_moving(radius, slide)
            rest, offset, force_norm = rest + slide, offset + slide, eye.slip_force_mN
        yield_mm = (eye.clearance_mm + force_norm / k_contact) * unit - offset
        if eye.creep_per_s > 0.0:
            slip = slip + rotvec_moving(radius, eye.creep_per_s * step_s * yield_mm)
        force = force_norm * unit
    trocar = rest + yield_mm
    eye_rotation = pin.exp3(rotvec_moving(radius, yield_mm)) @ pin.exp3(slip) @ disturbance
    reading = sensor_rotation(robot.angles(state.q_mm)) @ force \
        + sensor.noise_mN * rng.standard_normal(3)
    if sensor.resolution_mN > 0.0:
        reading = np.round(reading / sensor.resolution_mN) * sensor.resolution_mN

    requested = np.asarray(qdot_cmd_mm_s, dtype=float)
    if plant.joint_lag_s > 0:
        alpha = min(1.0, step_s / plant.joint_lag_s)
        requested = state.qdot_mm_s + alpha * (requested - state.qdot_mm_s)
    lower, upper, q = robot.joint_lower_mm, robot.joint_upper_mm, state.q_mm
    dq = requested * step_s
    moving = dq != 0
    room = np.where(dq > 0, upper - q, lower - q)
    scale = float(np.min(np.maximum(room[moving] / dq[moving], 0.0), initial=1.0))
    qdot = requested * scale
    q_next = np.clip(q + qdot * step_s, lower, upper)
    at_limit = ((q_next <= lower) & (requested < 0)) | ((q_next >= upper) & (requested > 0))
    next_state = PlantState(state.step + 1, (state.step + 1) * step_s, q_next, qdot,
                            EyeState(disturbance_rotvec, slip, yield_mm), at_limit)
    return ReferenceTwinStep(next_state, reading, force, trocar,
                             float(np.linalg.norm(lateral(trocar - gimbal_a))), eye_rotation)


def reference_twin_step_us(count: int) -> np.ndarray:
    """reference_twin_step timed as twin_step_us times the twin's step."""
    sim = Simulation.from_scenario(load_scenario("phantom-sweep"), "fixed")
    qdot = np.array(TWIN_QDOT_MM_S)
    state = sim.plant_state
    no_disturbance = np.zeros(3)

    def step() -> None:
        nonlocal state
        state = reference_twin_step(sim.scenario.plant, sim.robot, state, no_disturbance,
                                    qdot, sim.step_s, sim.rng).state
        if np.any(state.at_limit):
            state = sim.plant_state

    return time_calls_us(step, count)


def mcap_us_per_sample(count: int) -> float:
    """Writer time per recorded sample (all channels), from a real run's samples."""
    from sessions.recording import record_run

    scenario = load_scenario("phantom-sweep", ["run.step_s=0.001", "master.max_duration_s=100.0"])
    samples = run_scenario(scenario, "adaptive")[:count]
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        record_run(Path(folder) / "bench.mcap", scenario, "adaptive", scenario.seed, samples)
        elapsed = time.perf_counter() - start
    return elapsed / len(samples) * 1e6


def headless_realtime_factor(repeats: int = 5) -> float:
    """Simulated seconds per wall second of a headless run at the paper's 0.1 s step
    (phantom-sweep, adaptive, metrics included); the median of `repeats` runs."""
    scenario = load_scenario("phantom-sweep")
    factors = []
    for _ in range(repeats):
        start = time.perf_counter()
        samples = run_scenario(scenario, "adaptive")
        run_metrics(samples)
        factors.append(len(samples) * scenario.step_s / (time.perf_counter() - start))
    return statistics.median(factors)


# ---- the live loop ------------------------------------------------------------------

def _viewer(ws_url: str, seconds: float, counts: Any, index: int) -> None:
    """A viewer in a process of its own, as a browser tab would be: it reads the
    console's stream and its 3D scene (viser, through the console's proxy, decoding
    every frame); counts[2 * index] and counts[2 * index + 1] count their messages."""
    import threading

    from websockets.sync.client import connect

    from server.web.viser_wire import CAMERA, SUBPROTOCOL, decode_frame, encode

    end = time.monotonic() + seconds

    def read(socket: Any, slot: int, decode: Callable[[Any], Any]) -> None:
        while time.monotonic() < end:
            try:
                decode(socket.recv(timeout=1.0))
            except TimeoutError:
                continue
            counts[slot] += 1

    with connect(f"{ws_url}/api/stream", open_timeout=10) as stream, \
            connect(f"{ws_url}/viser", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                    open_timeout=10, max_size=None) as scene:
        scene.send(encode(CAMERA))  # viser serves a client once it has its camera
        scene_reader = threading.Thread(target=read,
                                        args=(scene, 2 * index + 1, decode_frame))
        scene_reader.start()
        read(stream, 2 * index, json.loads)
        scene_reader.join()


def wait_for_viewers(counts: Any, processes: list[multiprocessing.process.BaseProcess],
                     timeout_s: float) -> None:
    """Until every viewer has counted a stream message and a scene frame; RuntimeError
    if one exits first or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while not all(count > 0 for count in counts[:]):
        if any(p.exitcode is not None for p in processes):
            raise RuntimeError("a viewer exited before it read the stream and the scene")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the viewers did not read the stream and the scene within "
                               f"{timeout_s:g} s (messages read: {list(counts[:])})")
        time.sleep(0.05)


def live_loop(seconds: float, viewers: int, record: bool,
              progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The console at 1 kHz on the twin, as `rcm-console serve` runs it (the loop in its
    own process, on a CPU of its own when there are two or more; phantom-sweep's sweep
    preset playing, adaptive, learning), with its scene publisher, `viewers` viewers
    (stream and scene) and, if asked, a recording through the console's own recording
    path; returns the period error percentiles and the overrun fraction, counted by the
    loop itself, and each viewer's message rates."""
    from server.runtime.cpus import allowed_cpus, dedicated_cpu, pin_process
    from server.web.app import Console, create_app
    from server.web.serving import bind_listening_socket, serving_in_thread

    allowed = allowed_cpus()
    with tempfile.TemporaryDirectory() as folder:
        console = Console(load_scenario("phantom-sweep"), period_s=LOOP_PERIOD_S,
                          sessions_dir=folder, loop_cpu=dedicated_cpu())
        processes: list[multiprocessing.process.BaseProcess] = []
        spawn = multiprocessing.get_context("spawn")
        counts = spawn.Array("l", 2 * viewers)
        recorded: dict[str, Any] = {}
        start_timeout_s = VIEWER_START_TIMEOUT_S + VIEWER_START_EXTRA_S * viewers
        with contextlib.ExitStack() as stack:
            try:
                console.start()
                base = stack.enter_context(serving_in_thread(
                    create_app(console), bind_listening_socket("127.0.0.1", 0)))
                ws_url = base.replace("http://", "ws://")
                for index in range(viewers):
                    viewer = spawn.Process(target=_viewer,
                                           args=(ws_url, start_timeout_s + seconds + 30.0,
                                                 counts, index),
                                           daemon=True)
                    viewer.start()
                    processes.append(viewer)
                # The measurement starts once every viewer reads both (a viewer's
                # process takes seconds to start on a busy machine).
                wait_for_viewers(counts, processes, start_timeout_s)
                loop = console.loop
                if record:
                    console.recording.start("bench")
                loop.request(PlayPreset("sweep")).result(timeout=5)
                before, counts_before = loop.timing(), np.array(counts[:])
                started = time.monotonic()
                end = started + seconds
                while (now := time.monotonic()) < end:
                    time.sleep(min(1.0, end - now))
                    if progress is not None:
                        progress(1.0 - (end - time.monotonic()) / seconds)
                    if loop.status.preset is None:
                        loop.request(PlayPreset("sweep"))
                after, counts_after = loop.timing(), np.array(counts[:])
                measured_s = time.monotonic() - started
                if record:
                    recorded = console.recording.stop()["last"]
            finally:
                for viewer in processes:
                    viewer.terminate()
                    viewer.join(10)
                stack.close()
                console.stop()
                if allowed:
                    pin_process(allowed)  # the console kept its loop's CPU for itself
    ticks = after["ticks"] - before["ticks"]
    counts_per_bin = after["period_error_counts"] - before["period_error_counts"]
    rates = (counts_after - counts_before) / measured_s
    return {
        "loop_period_error_us_p50": histogram_percentile_us(counts_per_bin, 50),
        "loop_period_error_us_p99": histogram_percentile_us(counts_per_bin, 99),
        "loop_overrun_fraction": (after["overruns"] - before["overruns"]) / max(ticks, 1),
        "loop_ticks": int(ticks),
        "loop_samples_recorded": int(recorded.get("samples", 0)),
        "loop_recording_dropped": int(recorded.get("dropped", 0)),
        "loop_viewer_messages": [int(c) for c in counts[0::2]],
        "loop_viewer_scene_frames": [int(c) for c in counts[1::2]],
        # Over the measurement only (the totals above include the viewers' start).
        "loop_viewer_messages_per_s": [float(r) for r in rates[0::2]],
        "loop_viewer_scene_frames_per_s": [float(r) for r in rates[1::2]],
    }


def histogram_percentile_us(counts: np.ndarray, percentile: float) -> float:
    """The percentile of the period errors counted in `counts` (bins of
    PERIOD_ERROR_BIN_US, as `ControlLoop.timing` gives), as the upper edge of the bin
    it falls in: at most one bin width above the true value."""
    total = int(counts.sum())
    if total == 0:
        return math.nan
    index = int(np.searchsorted(np.cumsum(counts), percentile / 100.0 * total))
    return (index + 1) * PERIOD_ERROR_BIN_US
