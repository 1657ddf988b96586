"""server.web.camera_views: the whole view has the eye and the tool above its trocar
in its field of view; the close-up looks at the trocar on display from the direction
the labels are laid out for."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.scenario import load_scenario
from server.web.camera_views import CLOSE_UP_DISTANCE_MM, trocar_close_up, whole_view
from sessions.scene import CLOSE_UP_FROM


def _angle_from_axis_rad(view_position: np.ndarray, look_at: np.ndarray,
                         point: np.ndarray) -> float:
    axis = look_at - view_position
    to_point = point - view_position
    cosine = axis @ to_point / np.linalg.norm(axis) / np.linalg.norm(to_point)
    return math.acos(min(1.0, float(cosine)))


def test_the_whole_view_holds_the_eye_and_the_tool() -> None:
    eye = load_scenario("phantom-master-slave").plant.eye
    view = whole_view(eye.centre_mm, eye.radius_mm, eye.trocar_mm)
    position, look_at = np.array(view.position_mm), np.array(view.look_at_mm)
    centre, trocar = np.array(eye.centre_mm), np.array(eye.trocar_mm)
    bottom = centre - (trocar - centre)
    gimbal = trocar + 2.0 * (trocar - centre)  # the tool's shaft up to its gimbal
    for point in (bottom, trocar, gimbal):
        # Within the vertical half-angle (the wide 3D view is wider still).
        assert _angle_from_axis_rad(position, look_at, point) < view.fov_rad / 2


def test_the_close_up_looks_at_the_trocar_on_display() -> None:
    trocar = np.array([0.4, -0.3, -15.8])  # the eye has turned
    view = trocar_close_up(trocar)
    np.testing.assert_allclose(view.look_at_mm, trocar)
    offset = np.array(view.position_mm) - trocar
    assert np.linalg.norm(offset) == pytest.approx(CLOSE_UP_DISTANCE_MM)
    np.testing.assert_allclose(offset / np.linalg.norm(offset),
                               np.array(CLOSE_UP_FROM) / np.linalg.norm(CLOSE_UP_FROM))
    # About 14 mm of the scene from top to bottom: the markers are some 30 px across.
    assert 2 * CLOSE_UP_DISTANCE_MM * math.tan(view.fov_rad / 2) == pytest.approx(14, abs=1)
