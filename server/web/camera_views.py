"""The 3D view's camera presets (mm, base frame): the whole view, which frames the tool
and the eye and is where every browser starts, and the trocar close-up, from the
direction the scene's labels are laid out for (sessions.scene `CLOSE_UP_FROM`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sessions.scene import CLOSE_UP_FROM

WHOLE_VIEW = "Whole view"
TROCAR_CLOSE_UP = "Trocar close-up"
# The close-up: this far from the trocar, with a narrow field of view (less perspective),
# about 14 mm of the scene from top to bottom.
CLOSE_UP_DISTANCE_MM = 38.0
CLOSE_UP_FOV_RAD = math.radians(21.0)
# The whole view: the eye, the tool and the robot's lower stages (z up), from the front
# and aside.
WHOLE_VIEW_FROM = (0.55, -0.8, 0.25)
WHOLE_VIEW_FOV_RAD = math.radians(40.0)
NEAR_MM = 0.5
FAR_MM = 5000.0


@dataclass(frozen=True)
class CameraView:
    """Where the camera is, what it looks at (mm) and its vertical field of view."""

    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    fov_rad: float


def _view(look_at_mm: np.ndarray, from_direction: Sequence[float], distance_mm: float,
          fov_rad: float) -> CameraView:
    towards = np.asarray(from_direction, dtype=float)
    position = look_at_mm + distance_mm * towards / np.linalg.norm(towards)
    return CameraView(tuple(float(v) for v in position),  # type: ignore[arg-type]
                      tuple(float(v) for v in look_at_mm),  # type: ignore[arg-type]
                      fov_rad)


def trocar_close_up(trocar_mm: Sequence[float]) -> CameraView:
    """The trocar close-up: the RCM point in use, the trocar centre, the pivot, the force
    arrow and their labels fill the view."""
    return _view(np.asarray(trocar_mm, dtype=float), CLOSE_UP_FROM, CLOSE_UP_DISTANCE_MM,
                 CLOSE_UP_FOV_RAD)


def whole_view(eye_centre_mm: Sequence[float], eye_radius_mm: float,
               trocar_mm: Sequence[float]) -> CameraView:
    """The eye and the tool above its trocar, as tall again as the eye, in view."""
    centre = np.asarray(eye_centre_mm, dtype=float)
    trocar = np.asarray(trocar_mm, dtype=float)
    outward = (trocar - centre) / np.linalg.norm(trocar - centre)
    bottom = centre - eye_radius_mm * outward
    top = trocar + 3.0 * eye_radius_mm * outward  # the tool's shaft and the gimbal
    half_height_mm = 0.7 * float(np.linalg.norm(top - bottom))
    distance_mm = half_height_mm / math.tan(WHOLE_VIEW_FOV_RAD / 2.0)
    return _view((top + bottom) / 2.0, WHOLE_VIEW_FROM, distance_mm, WHOLE_VIEW_FOV_RAD)


def point_camera(camera: Any, view: CameraView) -> None:
    """Put viser's camera (a client's `CameraHandle` or the server's `initial_camera`)
    on `view`: look_at after position, as a client's camera moves both together."""
    camera.fov = view.fov_rad
    camera.near = NEAR_MM
    camera.far = FAR_MM
    camera.position = view.position_mm
    camera.look_at = view.look_at_mm
