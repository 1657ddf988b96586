"""HPSM kinematics: forward kinematics against the design's closed form, the RCM Jacobian
against finite differences, and the RCM constraint."""

import os
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.forces import base_to_sensor, sensor_rotation, sensor_to_base
from controller.kinematics import HpsmKinematics, default_urdf_path
from controller.step import rotation_columns


@pytest.fixture(scope="module")
def robot() -> HpsmKinematics:
    return HpsmKinematics()


def random_joints(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [rng.uniform(-10.0, 10.0, 5) for _ in range(n)]


def test_geometry_constants_come_from_the_urdf(robot: HpsmKinematics) -> None:
    assert robot.h_mm == pytest.approx(20.0)
    assert robot.d0_mm == pytest.approx(27.0)
    assert np.allclose(robot.joint_lower_mm, -12.0)
    assert np.allclose(robot.joint_upper_mm, 12.0)


def test_tool_axis_matches_the_two_gimbal_closed_form(robot: HpsmKinematics) -> None:
    for q in random_joints(np.random.default_rng(1), 20):
        gimbal_a = np.array([q[0], q[1], 0.0])
        gimbal_b = np.array([q[2], q[3], robot.h_mm])
        axis = (gimbal_a - gimbal_b) / np.linalg.norm(gimbal_a - gimbal_b)
        a_mm, t = robot.tool_axis(q)
        assert np.allclose(a_mm, gimbal_a, atol=1e-12)
        assert np.allclose(t, axis, atol=1e-12)
        assert np.allclose(robot.tip(q), gimbal_a + (robot.d0_mm + q[4]) * axis)
        theta = robot.angles(q)
        assert np.allclose(np.tan(theta), [(q[0] - q[2]) / robot.h_mm, (q[1] - q[3]) / robot.h_mm])


def test_joints_from_pose_inverts_the_angles(robot: HpsmKinematics) -> None:
    q = robot.joints_from_pose(np.array([1.0, -2.0]), np.array([0.1, -0.2]), 3.0)
    assert np.allclose(robot.angles(q), [0.1, -0.2])
    assert np.allclose(q[[0, 1, 4]], [1.0, -2.0, 3.0])


def material_point(robot: HpsmKinematics, q: np.ndarray, q_ref: np.ndarray,
                   depth_mm: float) -> np.ndarray:
    """The tool's material point that sits depth_mm below A at q_ref, seen at q."""
    a_mm, t = robot.tool_axis(q)
    return a_mm + (depth_mm + q[4] - q_ref[4]) * t


@pytest.mark.parametrize("depth_mm", [0.0, 15.0, 16.0, 30.0])
def test_jacobian_matches_finite_differences(robot: HpsmKinematics, depth_mm: float) -> None:
    eps = 1e-6
    for q in random_joints(np.random.default_rng(2), 15):
        jac = robot.jacobian(q, depth_mm)
        numeric = np.zeros((5, 5))
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = eps
            numeric[:3, j] = (material_point(robot, q + dq, q, depth_mm)
                              - material_point(robot, q - dq, q, depth_mm)) / (2 * eps)
            numeric[3:, j] = (robot.angles(q + dq) - robot.angles(q - dq)) / (2 * eps)
        assert np.allclose(jac, numeric, atol=1e-7), np.abs(jac - numeric).max()


def test_rotation_columns_keep_the_rcm_point_still(robot: HpsmKinematics) -> None:
    """qdot = Jinv[:, 3:5] thetadot moves the axis point at the RCM depth by nothing and
    turns the angles by exactly thetadot."""
    for q in random_joints(np.random.default_rng(3), 10):
        jac = robot.jacobian(q, 15.0)
        rotation_columns = np.linalg.inv(jac)[:, 3:5]
        thetadot = np.array([0.03, -0.02])
        twist = jac @ (rotation_columns @ thetadot)
        assert np.allclose(twist[:3], 0.0, atol=1e-12)
        assert np.allclose(twist[3:], thetadot, atol=1e-12)


def test_axis_rates_match_finite_differences(robot: HpsmKinematics) -> None:
    rng = np.random.default_rng(4)
    for q in random_joints(rng, 10):
        qdot = rng.normal(size=5)
        eps = 1e-6
        a_rate, t_rate = robot.axis_rates(q, qdot)
        a_plus, t_plus = robot.tool_axis(q + eps * qdot)
        a_minus, t_minus = robot.tool_axis(q - eps * qdot)
        assert np.allclose(a_rate, (a_plus - a_minus) / (2 * eps), atol=1e-6)
        assert np.allclose(t_rate, (t_plus - t_minus) / (2 * eps), atol=1e-6)


def test_sensor_rotation_is_eq2_and_round_trips() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        theta = rng.uniform(-0.5, 0.5, 2)
        rot = sensor_rotation(theta)
        expected = pin.exp3(np.array([0.0, theta[0], 0.0])) @ pin.exp3(
            np.array([theta[1], 0.0, 0.0]))
        assert np.allclose(rot, expected)
        assert np.allclose(rot.T @ rot, np.eye(3))
        assert np.linalg.det(rot) == pytest.approx(1.0)
        tau_xyz = rng.normal(size=3) * 100
        assert np.allclose(sensor_to_base(base_to_sensor(tau_xyz, theta), theta), tau_xyz)


def test_insertion_column_inverts_to_e5(robot: HpsmKinematics) -> None:
    """controller_step moves q5 alone for insertion: the angle rows of J do not depend on
    q5, so [J_t e5; 0; 0] = J e5 and Jinv of it is e5."""
    for q in random_joints(np.random.default_rng(6), 10):
        jac = robot.jacobian(q, 15.0)
        assert np.array_equal(jac[3:, 4], [0.0, 0.0])
        motion = np.linalg.inv(jac) @ np.concatenate([jac[:3, 4] * 0.7, [0.0, 0.0]])
        assert np.allclose(motion, [0.0, 0.0, 0.0, 0.0, 0.7], atol=1e-12)


def test_closed_form_tool_axis_is_pinocchios(robot: HpsmKinematics) -> None:
    """tool_axis (used inside jacobian) is the URDF chain's needle axis and lower gimbal."""
    needle = robot.model.getFrameId("needle_link")
    lower = robot.model.getFrameId("gimbal_a_link")
    for q in random_joints(np.random.default_rng(7), 10):
        pin.framesForwardKinematics(robot.model, robot.data, robot.urdf_configuration(q))
        a_mm, t = robot.tool_axis(q)
        assert np.allclose(-robot.data.oMf[needle].rotation[:, 2], t, atol=1e-12)
        assert np.allclose(robot.data.oMf[lower].translation * 1000.0, a_mm, atol=1e-9)


@pytest.mark.parametrize("depth_mm", [0.0, 15.0, 30.0])
def test_closed_form_jacobian_is_pinocchios(robot: HpsmKinematics, depth_mm: float) -> None:
    """jacobian (written out) is the URDF chain's frame Jacobian, moved to the RCM point."""
    for q in random_joints(np.random.default_rng(8), 50):
        reference = robot.urdf_jacobian(q, depth_mm)
        assert np.allclose(robot.jacobian(q, depth_mm), reference, rtol=0,
                           atol=1e-12 * np.abs(reference).max())


def test_rotation_columns_are_the_inverses_columns(robot: HpsmKinematics) -> None:
    """controller.step.rotation_columns (a 3x3 solve) is inv(J)[:, 3:5]."""
    rng = np.random.default_rng(9)
    for q in random_joints(rng, 200):
        jac = robot.jacobian(q, float(rng.uniform(0.0, 30.0)))
        reference = np.linalg.inv(jac)[:, 3:5]
        assert np.allclose(np.array(rotation_columns(jac)), reference, rtol=0,
                           atol=1e-12 * np.abs(reference).max())


def test_pose_is_angles_and_tool_axis(robot: HpsmKinematics) -> None:
    """The per-step pose (Python floats) holds the same numbers as angles and tool_axis."""
    for q in random_joints(np.random.default_rng(6), 10):
        pose = robot.pose(q)
        gimbal_a, axis = robot.tool_axis(q)
        assert pose.q_mm == tuple(q.tolist())
        assert pose.theta_rad == tuple(robot.angles(q).tolist())
        assert pose.gimbal_a_mm == tuple(gimbal_a.tolist())
        assert pose.axis == tuple(axis.tolist())
        assert np.array_equal(np.array(robot.jacobian_rows(pose, 7.0)), robot.jacobian(q, 7.0))


def _urdf_with(path: Path, joint: str, old: str, new: str) -> Path:
    """The shipped URDF with one attribute of one joint's block changed, at path."""
    text = default_urdf_path().read_text()
    start = text.index(f'<joint name="{joint}"')
    end = text.index("</joint>", start)
    block = text[start:end]
    assert block.count(old) == 1
    path.write_text(text[:start] + block.replace(old, new) + text[end:])
    return path


def test_the_shipped_urdf_passes_the_closed_form_check(tmp_path: Path) -> None:
    copy = tmp_path / "hpsm.urdf"
    copy.write_text(default_urdf_path().read_text())
    first, second = HpsmKinematics(copy), HpsmKinematics(copy)
    # Parsed once and shared (it is only read); each instance has its own Data.
    assert second.model is first.model
    assert second.data is not first.data


@pytest.mark.parametrize(("joint", "old", "new"), [
    ("gimbal_theta1", '<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>'),
    ("gimbal_theta2", '<axis xyz="1 0 0"/>', '<axis xyz="0.8 0.6 0"/>'),
    ("insertion", '<axis xyz="0 0 -1"/>', '<axis xyz="0 0 1"/>'),
])
def test_a_urdf_whose_chain_is_not_the_hpsms_fails_at_load(tmp_path: Path, joint: str,
                                                           old: str, new: str) -> None:
    """The per-step maths is the HPSM's closed form: a URDF with another chain would
    move the robot wrongly, so it is refused when loaded."""
    urdf = _urdf_with(tmp_path / "changed.urdf", joint, old, new)
    with pytest.raises(ValueError, match="chain is not the HPSM's"):
        HpsmKinematics(urdf)


def test_a_urdf_changed_on_disk_is_checked_again(tmp_path: Path) -> None:
    """The parsed-model cache is keyed by the file's state: an edited file is parsed and
    checked anew."""
    urdf = tmp_path / "hpsm.urdf"
    urdf.write_text(default_urdf_path().read_text())
    HpsmKinematics(urdf)
    _urdf_with(urdf, "gimbal_theta1", '<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>')
    stat = urdf.stat()
    os.utime(urdf, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    with pytest.raises(ValueError, match="chain is not the HPSM's"):
        HpsmKinematics(urdf)
