"""The two modules of the adaptive strategy, Eq. 3, and the AIRS baseline, in the twin."""

import itertools

import numpy as np
import pytest

from controller.forces import base_to_sensor, human_caused_rates
from controller.kinematics import HpsmKinematics
from controller.params import ControllerParams
from controller.rbf import RbfApproximator
from controller.scenario import load_scenario
from controller.simulation import Simulation
from controller.step import LearningState, OperatorCommand, controller_step


@pytest.fixture(scope="module")
def robot() -> HpsmKinematics:
    return HpsmKinematics()


@pytest.fixture(scope="module")
def rbf(robot: HpsmKinematics) -> RbfApproximator:
    return RbfApproximator.on_grid(robot.joint_lower_mm, robot.joint_upper_mm, 3, 15.2)


def module_for(robot, rbf, force_norm: float, rotating: bool) -> str:
    params = ControllerParams(strategy="adaptive", beta_mN=100.0, c_mN=100.0)
    command = OperatorCommand(np.array([0.05, 0.0]) if rotating else np.zeros(2), 0.0)
    tau_abc = base_to_sensor(np.array([force_norm, 0.0, 0.0]), np.zeros(2))
    out = controller_step(params, robot, rbf, LearningState.zeros(rbf.n_centres), np.zeros(5),
                          tau_abc, command, 0.1, robot.point_on_axis(np.zeros(5), 15.0))
    assert out.learning == (out.module != "idle")
    return out.module


@pytest.mark.parametrize(("force", "rotating", "expected"), [
    (90.0, True, "idle"),
    (150.0, True, "robot-caused"),
    (250.0, True, "robot-caused"),
    (90.0, False, "idle"),
    (150.0, False, "idle"),          # above beta but below beta + c: no human-caused
    (250.0, False, "human-caused"),
])
def test_module_switching(robot, rbf, force, rotating, expected) -> None:
    assert module_for(robot, rbf, force, rotating) == expected


def test_eq3_rates_point_toward_the_lateral_force() -> None:
    rates = human_caused_rates(np.array([300.0, -400.0, 0.0]), 0.1)
    assert rates[0] > 0 > rates[1]
    assert np.allclose(np.abs(rates), [0.1 * 0.6, 0.1 * 0.8])
    assert np.allclose(human_caused_rates(np.zeros(3), 0.1), 0.0)


def twin(strategy: str, **controller: float | str) -> Simulation:
    """The phantom twin without noise, the RCM in use 1 mm above the trocar."""
    overrides = ["sensor.noise_mN=0.0", "sensor.resolution_mN=0.0"]
    overrides += [f"controller.{k}={v!r}" if isinstance(v, str) else f"controller.{k}={v}"
                  for k, v in controller.items()]
    overrides = [o.replace("'", '"') for o in overrides]
    return Simulation.from_scenario(load_scenario("phantom-master-slave", overrides), strategy)


def test_eq3_rotation_reduces_a_human_caused_force() -> None:
    """After the eye is rolled, Eq. 3 rates alone (learning off: l_r = 0) lower the force."""
    sim = twin("adaptive", l_r=0.0)
    sim.rotate_eye(0.02, (1.0, 0.0, 0.0), 0.0)
    forces, modules = [], []
    for _ in range(30):
        sample = sim.step(OperatorCommand.zero())
        forces.append(np.linalg.norm(sample.true_force_mN))
        modules.append(sample.module)
    assert forces[0] > 200.0 and modules[0] == "human-caused"
    assert forces[-1] < forces[0] - 50.0
    # While the module turns the tool toward the force, the force falls step by step.
    active = [f for f, m in zip(forces, modules, strict=True) if m == "human-caused"]
    assert len(active) >= 3
    assert all(b < a for a, b in itertools.pairwise(active))


def test_rotation_about_the_true_trocar_leaves_no_lateral_force() -> None:
    """kappa = 0 and the RCM in use at the trocar centre: rotations keep the force at zero
    (the twin's clearance is 0.01 mm; integrating the joints over 0.1 s steps drifts by
    a second-order amount, a few micrometres over 40 steps)."""
    sim = twin("fixed", rcm_depth_mm=16.0)
    for _ in range(40):
        sample = sim.step(OperatorCommand(np.array([0.05, -0.03]), 0.0))
        assert np.all(sample.true_force_mN == 0.0)
        assert sample.rcm_error_mm < 0.005
        assert np.allclose(sample.pivot_mm, sample.rcm_point_mm, atol=1e-9)
    assert np.all(np.abs(sample.theta_rad) > 0.05)


def test_fixed_rcm_above_the_trocar_builds_force_that_pushes_back() -> None:
    """Sign convention: rotating theta1 positive about a point above the trocar moves the
    tool at the trocar toward +x; the trocar pushes it back (tau_x < 0)."""
    sim = twin("fixed")
    for _ in range(20):
        sample = sim.step(OperatorCommand(np.array([0.05, 0.0]), 0.0))
    assert sample.true_force_mN[0] < -50.0
    assert sample.tau_xyz_mN[0] == pytest.approx(sample.true_force_mN[0])


@pytest.mark.parametrize("variant", ["stall", "literal"])
def test_airs_decelerates_motion_that_raises_the_force(variant: str) -> None:
    sim = twin("airs", airs_variant=variant)
    command = OperatorCommand(np.array([0.05, 0.0]), 0.0)
    decelerated = []
    for _ in range(40):
        sample = sim.step(command)
        if sample.module == "airs":
            decelerated.append(sample.theta_rate_rad_s[0])
    assert decelerated, "the force never passed beta"
    assert all(0.0 <= rate < 0.05 for rate in decelerated)
    if variant == "stall":
        assert all(rate == pytest.approx(0.0) for rate in decelerated)
    else:
        assert all(rate == pytest.approx(0.045) for rate in decelerated)


def test_adaptive_learns_a_new_pivot_and_keeps_the_force_lower() -> None:
    fixed, adaptive = twin("fixed"), twin("adaptive")
    command = OperatorCommand(np.array([0.05, 0.0]), 0.0)
    fixed_forces = [fixed.step(command).tau_norm_mN for _ in range(40)]
    adaptive_samples = [adaptive.step(command) for _ in range(40)]
    assert max(s.tau_norm_mN for s in adaptive_samples) < 0.5 * max(fixed_forces)
    learned = [s for s in adaptive_samples if s.learning]
    assert learned and learned[0].module == "robot-caused"
    # The effective pivot moved down toward the trocar (16 mm below A at home).
    assert adaptive_samples[-1].pivot_mm[2] < -15.2
