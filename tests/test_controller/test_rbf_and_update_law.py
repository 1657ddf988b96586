"""The RBF approximator (Eq. 12, 24, 25) and the update law (Eq. 21-23) as gradient
descent on g = |tau|^2 / 2 (Eq. 13)."""

from dataclasses import replace

import numpy as np
import pytest

from controller.forces import base_to_sensor
from controller.kernels import kappa
from controller.kinematics import HpsmKinematics
from controller.params import ControllerParams
from controller.rbf import RbfApproximator, bandwidth_eq25, grid_axes
from controller.step import LearningState, OperatorCommand, controller_step
from controller.twin.eye import EyeParams, EyeState, solve_contact
from controller.twin.sensor import SensorParams, read_sensor

LOWER = np.full(5, -12.0)
UPPER = np.full(5, 12.0)


def test_centres_and_bandwidth_follow_eq24_and_eq25() -> None:
    axes = grid_axes(LOWER, UPPER, 5)
    assert all(np.allclose(a, [-12, -6, 0, 6, 12]) for a in axes)
    rbf = RbfApproximator.on_grid(LOWER, UPPER, 5, 15.2)
    assert rbf.n_centres == 5**5
    assert rbf.centres().shape == (3125, 5)
    # Eq. 25 with n = 5 joints; the paper's 15.2 corresponds to n = 10.
    assert bandwidth_eq25(LOWER, UPPER, 5) == pytest.approx(np.sqrt(5 * (24 / 5) ** 2))
    assert bandwidth_eq25(LOWER, UPPER, 5) == pytest.approx(10.73, abs=0.01)


def test_factorised_features_equal_the_direct_formula() -> None:
    rbf = RbfApproximator.on_grid(LOWER, UPPER, 4, 9.0)
    centres = rbf.centres()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-12, 12, 5)
        direct = np.exp(-np.sum((q - centres) ** 2, axis=1) / 9.0**2)
        assert np.allclose(rbf.features(q), direct, rtol=1e-12, atol=0)


def test_kappa_is_w_s_plus_b() -> None:
    rng = np.random.default_rng(1)
    weights = rng.normal(size=(5, 2, 7))
    bias, features = rng.normal(size=(5, 2)), rng.normal(size=7)
    expected = np.einsum("jik,k->ji", weights, features) + bias
    assert np.allclose(kappa(weights, bias, features), expected)


def test_bad_rbf_configuration_is_refused() -> None:
    with pytest.raises(ValueError, match="p must be at least 2"):
        RbfApproximator.on_grid(LOWER, UPPER, 1, 15.2)
    with pytest.raises(ValueError, match="sigma must be positive"):
        RbfApproximator.on_grid(LOWER, UPPER, 5, 0.0)


@pytest.fixture(scope="module")
def robot() -> HpsmKinematics:
    return HpsmKinematics()


def learning_step(robot: HpsmKinematics, params: ControllerParams, q: np.ndarray,
                  tau_abc: np.ndarray, theta_rate: np.ndarray, rbf: RbfApproximator,
                  state: LearningState) -> LearningState:
    out = controller_step(params, robot, rbf, state, q, tau_abc,
                          OperatorCommand(theta_rate, 0.0), 0.1,
                          robot.point_on_axis(q, params.rcm_depth_mm))
    assert out.learning
    return out.state


def test_update_is_minus_lr_times_gradient_of_the_linear_spring_loss(robot) -> None:
    """With the paper's spring (Eq. 17: next force = tau - lambda * step * J_t qdot, force
    on the tool), Delta(W, b) = -(l_r / lambda) * d g / d(W, b) at the current force."""
    rbf = RbfApproximator.on_grid(robot.joint_lower_mm, robot.joint_upper_mm, 3, 15.2)
    rng = np.random.default_rng(2)
    q = rng.uniform(-6, 6, 5)
    theta = robot.angles(q)
    tau_xyz = np.array([-180.0, 120.0, 30.0])
    tau_abc = base_to_sensor(tau_xyz, theta)
    theta_rate = np.array([0.04, -0.03])
    params = ControllerParams(strategy="adaptive", beta_mN=0.0, l_r=2.0,
                              lr_unit_mm_per_mN_rad2=0.01)
    stiffness = 500.0
    step_s = 0.1
    start = LearningState(rng.normal(size=(5, 2, rbf.n_centres)) * 1e-3,
                          rng.normal(size=(5, 2)) * 1e-3)
    after = learning_step(robot, params, q, tau_abc, theta_rate, rbf, start)

    jac = robot.jacobian(q, params.rcm_depth_mm)
    rotation_columns = np.linalg.inv(jac)[:, 3:5]
    features = rbf.features(q)

    def loss(state: LearningState) -> float:
        qdot = (rotation_columns + kappa(state.weights, state.bias, features)) @ theta_rate
        qdot_start = (rotation_columns + kappa(start.weights, start.bias, features)) @ theta_rate
        force = tau_xyz - stiffness * step_s * jac[:3] @ (qdot - qdot_start)
        return 0.5 * float(force @ force)

    eps = 1e-4
    gain = params.learning_gain / stiffness
    picks = [(j, i, k) for j in range(5) for i in range(2) for k in (0, 5, 13)]
    for j, i, k in picks:
        bump = np.zeros_like(start.weights)
        bump[j, i, k] = eps
        grad = (loss(replace(start, weights=start.weights + bump))
                - loss(replace(start, weights=start.weights - bump))) / (2 * eps)
        assert after.weights[j, i, k] - start.weights[j, i, k] == pytest.approx(
            -gain * grad, rel=1e-6, abs=1e-12)
    for j in range(5):
        for i in range(2):
            bump = np.zeros_like(start.bias)
            bump[j, i] = eps
            grad = (loss(replace(start, bias=start.bias + bump))
                    - loss(replace(start, bias=start.bias - bump))) / (2 * eps)
            assert after.bias[j, i] - start.bias[j, i] == pytest.approx(
                -gain * grad, rel=1e-6, abs=1e-12)


def test_update_descends_the_twins_own_force(robot) -> None:
    """Against the twin's trocar model (lateral spring, clearance, eye compliance), with the
    RCM in use at the contact depth: the update equals -(l_r / k_series) grad g, where g
    is computed from the twin's force after one step of motion."""
    rbf = RbfApproximator.on_grid(robot.joint_lower_mm, robot.joint_upper_mm, 3, 15.2)
    eye = EyeParams(trocar_mm=(0.3, -0.2, -16.0), clearance_mm=0.01)
    q = np.array([0.5, -0.4, 1.0, -0.6, 0.0])
    gimbal_a, axis = robot.tool_axis(q)
    depth = float((np.asarray(eye.trocar_mm) - gimbal_a) @ axis)
    params = ControllerParams(strategy="adaptive", beta_mN=0.0, rcm_depth_mm=depth,
                              l_r=1.0, lr_unit_mm_per_mN_rad2=0.01)
    step_s = 0.1

    def twin_force(q_now: np.ndarray) -> np.ndarray:
        a_now, t_now = robot.tool_axis(q_now)
        return solve_contact(eye, EyeState.rest(), a_now, t_now, step_s).force_mN

    tau_xyz = twin_force(q)
    assert np.linalg.norm(tau_xyz) > 50.0
    sensor = SensorParams(noise_mN=0.0, resolution_mN=0.0)
    tau_abc = read_sensor(sensor, tau_xyz, robot.angles(q), np.random.default_rng(0))
    theta_rate = np.array([0.05, 0.02])
    start = LearningState.zeros(rbf.n_centres)
    after = learning_step(robot, params, q, tau_abc, theta_rate, rbf, start)

    jac = robot.jacobian(q, depth)
    rotation_columns = np.linalg.inv(jac)[:, 3:5]
    features = rbf.features(q)

    def loss(bias: np.ndarray) -> float:
        qdot = (rotation_columns + kappa(start.weights, bias, features)) @ theta_rate
        force = twin_force(q + step_s * qdot)
        return 0.5 * float(force @ force)

    eps = 1e-5
    gain = params.learning_gain / eye.series_stiffness_mN_per_mm
    for j in range(5):
        for i in range(2):
            bump = np.zeros((5, 2))
            bump[j, i] = eps
            grad = (loss(start.bias + bump) - loss(start.bias - bump)) / (2 * eps)
            assert after.bias[j, i] == pytest.approx(-gain * grad, rel=2e-2, abs=1e-9)
    # And the step really lowers the twin's force.
    qdot_before = rotation_columns @ theta_rate
    qdot_after = (rotation_columns + kappa(after.weights, after.bias, features)) @ theta_rate
    assert np.linalg.norm(twin_force(q + step_s * qdot_after)) < np.linalg.norm(
        twin_force(q + step_s * qdot_before))


def test_no_rotation_command_means_no_robot_caused_learning(robot) -> None:
    """The update is proportional to thetadot: with no rotation and a force between beta
    and beta + c, nothing is learned."""
    rbf = RbfApproximator.on_grid(robot.joint_lower_mm, robot.joint_upper_mm, 3, 15.2)
    params = ControllerParams(strategy="adaptive", beta_mN=100.0, c_mN=100.0)
    state = LearningState.zeros(rbf.n_centres)
    out = controller_step(params, robot, rbf, state, np.zeros(5), np.array([150.0, 0, 0]),
                          OperatorCommand.zero(), 0.1, robot.point_on_axis(np.zeros(5), 15.0))
    assert not out.learning and out.module == "idle"
    assert np.all(out.state.weights == 0) and np.all(out.state.bias == 0)
