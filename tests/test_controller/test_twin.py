"""The twin plant: joint limits, the eye and trocar model, the sensor, determinism."""

import itertools

import numpy as np
import pinocchio as pin
import pytest

from controller.kinematics import HpsmKinematics
from controller.scenario import load_scenario
from controller.simulation import Simulation, run_scenario
from controller.step import OperatorCommand
from controller.twin.eye import EyeParams, EyeState, solve_contact
from controller.twin.plant import limit_scale
from controller.twin.sensor import SensorParams, read_sensor

LOWER, UPPER = np.full(5, -12.0), np.full(5, 12.0)


def test_limit_scale_shortens_the_whole_step() -> None:
    q = np.array([11.0, 0.0, -11.5, 0.0, 0.0])
    dq = np.array([2.0, 1.0, -1.0, 0.0, 0.0])
    assert limit_scale(q, dq, LOWER, UPPER) == pytest.approx(0.5)
    assert limit_scale(np.zeros(5), dq, LOWER, UPPER) == 1.0
    assert limit_scale(np.full(5, 12.0), np.ones(5), LOWER, UPPER) == 0.0
    # Moving away from a bound is free.
    assert limit_scale(np.full(5, 12.0), -np.ones(5), LOWER, UPPER) == 1.0


def test_limit_scale_chooses_as_min_and_max_do_at_the_edges() -> None:
    """Bit for bit the scale of min(scale, max(room / dq, 0.0)), as it was written
    before it lost its calls: signed zeros at a bound, nan and inf steps included."""
    def with_min_max(q: list[float], dq: list[float]) -> float:
        scale = 1.0
        for qj, dqj, lo, hi in zip(q, dq, LOWER.tolist(), UPPER.tolist(), strict=True):
            room = (hi - qj) if dqj > 0 else (lo - qj) if dqj < 0 else None
            if room is not None:
                scale = min(scale, max(room / dqj, 0.0))
        return scale

    values = [-12.0, 12.0, -0.0, 0.0, 3.5, -13.0, 13.0, float("nan"), float("inf")]
    steps = [-1.0, 1.0, 0.0, -0.0, 24.0, float("nan"), float("inf"), -float("inf")]
    rng = np.random.default_rng(5)
    for _ in range(2000):
        q = [values[i] for i in rng.integers(len(values), size=5)]
        dq = [steps[i] for i in rng.integers(len(steps), size=5)]
        expected = with_min_max(q, dq)
        got = limit_scale(q, dq, LOWER.tolist(), UPPER.tolist())
        assert np.array([got]).tobytes() == np.array([expected]).tobytes(), (q, dq)


def test_a_rotation_that_reaches_a_bound_stops_there_and_stays_an_rcm_rotation() -> None:
    scenario = load_scenario("phantom-sweep", ["controller.rcm_depth_mm=16.0",
                                               "sensor.noise_mN=0.0"])
    sim = Simulation.from_scenario(scenario, "fixed")
    for _ in range(80):
        sample = sim.step(OperatorCommand(np.array([0.085, 0.085]), 0.0))
    assert np.any(sample.at_limit)
    assert np.any(np.isclose(np.abs(sim.plant_state.q_mm), 12.0))
    assert sample.rcm_error_mm < 0.01
    assert np.all(sample.true_force_mN == 0.0)


def test_force_is_a_series_spring_beyond_the_clearance_toward_the_trocar() -> None:
    eye = EyeParams(clearance_mm=0.01, contact_stiffness_mN_per_mm=1000.0,
                    rotational_stiffness_mNmm_per_rad=1000.0 * 144.0)
    axis = np.array([0.0, 0.0, -1.0])
    for offset_mm, expected in [(0.005, 0.0), (0.01, 0.0), (0.11, 500.0 * 0.1)]:
        contact = solve_contact(eye, EyeState.rest(), np.array([offset_mm, 0.0, 0.0]), axis, 0.1)
        assert np.linalg.norm(contact.force_mN) == pytest.approx(expected)
    # The trocar (at x = 0) pushes the tool (at +x) back toward -x, and yields toward it.
    assert contact.force_mN[0] < 0
    assert 0.0 < contact.trocar_mm[0] < 0.11
    assert contact.offset_mm == pytest.approx(0.11 - 50.0 / 1000.0)


def test_eye_slips_above_the_breakaway_force() -> None:
    eye = EyeParams(slip_force_mN=300.0)
    axis = np.array([0.0, 0.0, -1.0])
    contact = solve_contact(eye, EyeState.rest(), np.array([1.0, 0.0, 0.0]), axis, 0.1)
    assert np.linalg.norm(contact.force_mN) == pytest.approx(300.0)
    assert np.linalg.norm(contact.state.slip_rotvec) > 0
    # The slipped eye stays where it went: the same pose now gives the breakaway force or less.
    again = solve_contact(eye, contact.state, np.array([1.0, 0.0, 0.0]), axis, 0.1)
    assert np.linalg.norm(again.force_mN) <= 300.0 + 1e-9


def test_damped_eye_adds_force_while_the_offset_grows_and_relaxes_to_the_spring() -> None:
    """Kelvin-Voigt eye: a fast push meets more force than the series spring; held still,
    the force relaxes to the quasi-static value; with no damping it is that value."""
    damped = EyeParams(rotational_damping_mNmms_per_rad=14400.0, slip_force_mN=0.0)
    still = EyeParams(rotational_damping_mNmms_per_rad=0.0, slip_force_mN=0.0)
    axis = np.array([0.0, 0.0, -1.0])
    tool = np.array([0.2, 0.0, 0.0])
    spring = np.linalg.norm(solve_contact(still, EyeState.rest(), tool, axis, 0.1).force_mN)
    assert spring == pytest.approx(still.series_stiffness_mN_per_mm * (0.2 - 0.01))
    state = EyeState.rest()
    forces = []
    for _ in range(40):
        contact = solve_contact(damped, state, tool, axis, 0.1)
        forces.append(float(np.linalg.norm(contact.force_mN)))
        state = contact.state
    assert forces[0] > 1.2 * spring
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(forces))
    assert forces[-1] == pytest.approx(spring, rel=1e-6)


def test_sensor_noise_and_quantisation() -> None:
    rng = np.random.default_rng(0)
    theta = np.array([0.1, -0.05])
    readings = np.array([read_sensor(SensorParams(2.0, 10.0), np.array([100.0, 0, 0]), theta, rng)
                         for _ in range(200)])
    assert np.allclose(readings / 10.0, np.round(readings / 10.0))
    exact = read_sensor(SensorParams(0.0, 0.0), np.array([100.0, 0, 0]), theta, rng)
    assert np.linalg.norm(exact) == pytest.approx(100.0)


def test_same_seed_same_run_bit_for_bit() -> None:
    scenario = load_scenario("phantom-master-slave")
    first = run_scenario(scenario, "adaptive", seed=3)
    second = run_scenario(scenario, "adaptive", seed=3)
    other = run_scenario(scenario, "adaptive", seed=4)
    assert [s.to_dict() for s in first] == [s.to_dict() for s in second]
    assert [s.tau_abc_mN.tolist() for s in first] != [s.tau_abc_mN.tolist() for s in other]


def test_reset_replays_the_same_run() -> None:
    sim = Simulation.from_scenario(load_scenario("phantom-master-slave"), "adaptive")
    command = OperatorCommand(np.array([0.05, 0.0]), 0.1)
    first = [sim.step(command).to_dict() for _ in range(30)]
    sim.reset()
    assert [sim.step(command).to_dict() for _ in range(30)] == first


def test_urdf_pose_puts_the_tip_where_the_kinematics_says() -> None:
    robot = HpsmKinematics()
    q = np.array([1.0, -2.0, 3.0, 0.5, 2.0])
    pin.framesForwardKinematics(robot.model, robot.data, robot.urdf_configuration(q))
    tip = robot.data.oMf[robot.model.getFrameId("tip_link")].translation * 1000.0
    upper = robot.data.oMf[robot.model.getFrameId("upper_y_link")].translation * 1000.0
    assert np.allclose(tip, robot.tip(q))
    assert np.allclose(upper, [q[2], q[3], robot.h_mm])
