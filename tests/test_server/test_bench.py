"""`rcm-console bench`: the reference steps (controller and twin) equal the optimised
ones, and the command prints every promised key: per viewer count, per robot link
transport, the sweep's throughput."""

import json
import subprocess
import sys

import numpy as np
import pytest

from controller import kernels
from controller.forces import base_to_sensor
from controller.scenario import load_scenario
from controller.simulation import Simulation
from controller.step import LearningState, OperatorCommand, controller_step
from controller.twin.plant import advance, eye_disturbance, observe
from server import bench as bench_module
from server.bench import StepBench, reference_adaptive_step, reference_twin_step
from server.cli.bench import format_table

KEYS = ("controller_step_us_median", "controller_step_us_p99",
        "controller_step_numpy_us_median", "numpy_over_controller", "reference_step_us_median",
        "twin_step_us_median", "reference_twin_step_us_median", "reference_over_twin",
        "loop_period_error_us_p50", "loop_period_error_us_p99",
        "loop_overrun_fraction", "mcap_us_per_sample", "headless_realtime_factor",
        "sweep_runs_per_s")
VIEWER_KEYS = ("loop_period_error_us_p50", "loop_period_error_us_p99",
               "loop_overrun_fraction")
VIEWER_RATES = ("viewer_stream_hz", "viewer_stream_hz_min", "viewer_scene_hz",
                "viewer_scene_hz_min")
LINK_KEYS = ("robot_link_latency_us_p50", "robot_link_latency_us_p99",
             "robot_link_latency_us_p999", "robot_link_latency_us_max",
             "robot_link_missed_fraction", "robot_link_late_fraction",
             "robot_link_unanswered_fraction")


@pytest.mark.parametrize("rotating", [True, False])
def test_reference_and_optimised_steps_agree(rotating: bool) -> None:
    bench = StepBench.create()
    rng = np.random.default_rng(7)
    centres = bench.rbf.centres()
    state_a = state_b = LearningState(rng.normal(size=(5, 2, bench.rbf.n_centres)) * 1e-3,
                                      rng.normal(size=(5, 2)) * 1e-3)
    params = bench.params.updated(beta_mN=50.0, c_mN=50.0)
    command = OperatorCommand(np.array([0.05, -0.03]) if rotating else np.zeros(2), 0.2)
    for _ in range(5):
        q = rng.uniform(-8, 8, 5)
        tau_abc = base_to_sensor(rng.normal(size=3) * 300.0, bench.robot.angles(q))
        out = controller_step(params, bench.robot, bench.rbf, state_a, q, tau_abc, command,
                              0.001, bench.rcm_point_mm)
        qdot, state_b = reference_adaptive_step(params, bench.robot, centres,
                                                bench.rbf.sigma_mm, state_b, q, tau_abc,
                                                command, 0.001, bench.rcm_point_mm)
        assert out.learning
        assert out.module == ("robot-caused" if rotating else "human-caused")
        assert np.allclose(out.qdot_mm_s, qdot, rtol=1e-10, atol=1e-12)
        assert np.allclose(out.state.weights, state_b.weights, rtol=1e-10, atol=1e-15)
        assert np.allclose(out.state.bias, state_b.bias, rtol=1e-10, atol=1e-15)
        state_a = out.state


def test_the_step_is_timed_on_each_kernel_in_turn(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = []
    monkeypatch.setattr(bench_module, "time_calls_us",
                        lambda call, count: seen.append(kernels.active()) or np.ones(count))
    times = bench_module.controller_step_us(30, ("numba", "numpy"), rounds=3)
    assert seen == ["numba", "numpy"] * 3  # alternating, so that load moves both alike
    assert {choice: len(t) for choice, t in times.items()} == {"numba": 30, "numpy": 30}


@pytest.mark.slow
def test_bench_json_prints_every_key() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "bench", "--seconds", "2", "--steps", "200",
         "--viewers", "1,0", "--robot-link", "--json"],
        capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in KEYS:
        assert isinstance(report[key], float) and report[key] >= 0, key
    assert report["loop_ticks"] > 0  # 355 in the 2 s on a machine at load 20: not timed
    assert report["loop_viewer_messages"][0] > 0  # the viewer read the stream
    assert report["loop_viewer_scene_frames"][0] > 0  # and the 3D scene
    assert report["reference_step_us_median"] > 0
    assert report["controller_step_kernels"] == "numba"  # the test extra installs it
    # Each viewer count, the first also under the keys above.
    assert report["loop_viewer_counts"] == [1, 0] and report["loop_viewers"] == 1
    for count in (1, 0):
        for key in VIEWER_KEYS:
            assert report[f"{key}_{count}_viewers"] >= 0, (key, count)
    assert report["loop_overrun_fraction_1_viewers"] == report["loop_overrun_fraction"]
    for key in VIEWER_RATES:
        assert report[f"{key}_1_viewers"] > 0, key
        assert report[f"{key}_0_viewers"] is None, key
    # The robot link, both ways: the robot sent states and saw them answered.
    for transport in ("udp", "tcp"):
        for key in LINK_KEYS:
            assert isinstance(report[f"{key}_{transport}"], float), (key, transport)
        assert report[f"robot_link_states_{transport}"] > 0, transport
        assert 0 <= report[f"robot_link_missed_fraction_{transport}"] <= 1
        assert report[f"robot_link_latency_us_p50_{transport}"] > 0
    assert report["sweep_runs"] == 40 and report["sweep_jobs"] >= 1
    table = format_table(report)  # the text output, from the same numbers
    for heading in ("sweep throughput: 40 runs", "1 kHz loop with 1 viewers",
                    "1 kHz loop with 0 viewers", "robot link over udp", "robot link over tcp"):
        assert heading in table, heading


@pytest.mark.parametrize(("argument", "value"), [("--seconds", "0"), ("--viewers", "11"),
                                                ("--viewers", "2,2"), ("--viewers", "-1"),
                                                ("--viewers", "two")])
def test_bench_refuses_bad_arguments(argument: str, value: str) -> None:
    result = subprocess.run([sys.executable, "-m", "server.cli", "bench", argument, value],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and argument in result.stderr, result.stderr


@pytest.mark.parametrize("scenario, overrides", [
    ("phantom-sweep", ()),  # slips at breakaway
    ("porcine-sweep", ("robot.joint_lag_s=0.15",)),  # slip, creep and a joint lag
    ("phantom-master-slave", ("eye.rotational_damping_mNmms_per_rad=0.0",)),  # eye turned
])
def test_reference_and_optimised_twin_steps_agree(scenario: str, overrides: tuple[str, ...]
                                                  ) -> None:
    sim = Simulation.from_scenario(load_scenario(scenario, list(overrides)), "fixed")
    plant, robot, step_s = sim.scenario.plant, sim.robot, sim.step_s
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    events = list(sim.scenario.events)
    qdot = np.array([-0.4, 0.3, -0.9, 0.8, 0.2])
    state, contacts, slipped = sim.plant_state, 0, 0
    for _ in range(120):
        contact, reading = observe(plant, robot, state, events, step_s, rng_a)
        after = advance(plant, robot, state, contact, qdot, step_s)
        reference = reference_twin_step(plant, robot, state, eye_disturbance(events, state.t_s),
                                        qdot, step_s, rng_b)
        close = dict(rtol=1e-9, atol=1e-9)
        assert np.allclose(reading, reference.reading_mN, **close)
        assert np.allclose(contact.force_mN, reference.force_mN, **close)
        assert np.allclose(contact.trocar_mm, reference.trocar_mm, **close)
        assert np.isclose(contact.offset_mm, reference.offset_mm, **close)
        assert np.allclose(contact.eye_rotation, reference.eye_rotation, **close)
        for name in ("q_mm", "qdot_mm_s", "at_limit"):
            assert np.allclose(getattr(after, name), getattr(reference.state, name), **close)
        for name in ("slip_rotvec", "yield_mm"):
            assert np.allclose(getattr(after.eye, name), getattr(reference.state.eye, name),
                               **close)
        contacts += bool(np.any(contact.force_mN))
        slipped += not np.array_equal(after.eye.slip_rotvec, state.eye.slip_rotvec)
        state = sim.plant_state if np.any(after.at_limit) else after
    assert contacts > 10 and (slipped > 0 or scenario == "phantom-master-slave")
