"""`rcm-console bench`: the reference steps (controller and twin) equal the optimised
ones, and the command prints every promised key."""

import json
import subprocess
import sys

import numpy as np
import pytest

from controller.forces import base_to_sensor
from controller.scenario import load_scenario
from controller.simulation import Simulation
from controller.step import LearningState, OperatorCommand, controller_step
from controller.twin.plant import advance, eye_disturbance, observe
from server.bench import StepBench, reference_adaptive_step, reference_twin_step

KEYS = ("controller_step_us_median", "controller_step_us_p99", "reference_step_us_median",
        "twin_step_us_median", "reference_twin_step_us_median", "reference_over_twin",
        "loop_period_error_us_p50", "loop_period_error_us_p99",
        "loop_overrun_fraction", "mcap_us_per_sample", "headless_realtime_factor")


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


@pytest.mark.slow
def test_bench_json_prints_every_key() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "bench", "--seconds", "2", "--steps", "200",
         "--viewers", "1", "--json"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in KEYS:
        assert isinstance(report[key], float) and report[key] >= 0, key
    assert report["loop_ticks"] > 1000
    assert report["loop_viewer_messages"][0] > 0  # the viewer read the stream
    assert report["loop_viewer_scene_frames"][0] > 0  # and the 3D scene
    assert report["reference_step_us_median"] > 0


def test_bench_refuses_bad_arguments() -> None:
    result = subprocess.run([sys.executable, "-m", "server.cli", "bench", "--seconds", "0"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--seconds" in result.stderr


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
