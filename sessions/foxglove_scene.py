"""A sample as Foxglove draws it: `foxglove.FrameTransform`s and a `foxglove.SceneUpdate`
of the twin's markers (sessions.scene `twin_markers`, as the console draws them), in
metres (Foxglove's 3D panel works in metres; the controller in mm).

Frames: `tool` sits at the lower gimbal A with its z axis along the tool axis; `eye`
sits at the eye centre, turned with the eye.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pinocchio as pin

from controller.scenario import build_scenario
from sessions.scene import (
    ARROW_HEAD_LENGTH_MM,
    ARROW_HEAD_RADIUS_MM,
    ARROW_SHAFT_RADIUS_MM,
    CANNULA_COLOUR,
    CANNULA_LENGTH_MM,
    CANNULA_OPACITY,
    CANNULA_RADIUS_MM,
    EYE_COLOUR,
    EYE_LINE_COLOUR,
    EYE_OPACITY,
    LABEL_HEIGHT_MM,
    LEADER_THICKNESS_MM,
    MM_PER_M,
    TOOL_COLOUR,
    TOOL_RADIUS_MM,
    Arrow,
    Colour,
    Label,
    Sphere,
    circle_points,
    twin_markers,
)

_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
               "models")
_LINE_STRIP = 0


def _timestamp(log_time_ns: int) -> dict[str, int]:
    return {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}


def _vector3(v_mm: Iterable[float]) -> dict[str, float]:
    x, y, z = (float(c) / MM_PER_M for c in v_mm)
    return {"x": x, "y": y, "z": z}


def _quaternion(rotation: np.ndarray) -> dict[str, float]:
    x, y, z, w = pin.Quaternion(np.asarray(rotation, dtype=float)).coeffs()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _rotation_from(unit_from: np.ndarray, unit_to: np.ndarray) -> dict[str, float]:
    x, y, z, w = pin.Quaternion.FromTwoVectors(unit_from, unit_to).coeffs()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def colour(rgb: Colour, opacity: float = 1.0) -> dict[str, float]:
    """A scene colour (0-255 RGB) as Foxglove's Color (0-1 RGBA)."""
    r, g, b = (c / 255.0 for c in rgb)
    return {"r": r, "g": g, "b": b, "a": opacity}


def _sphere(sphere: Sphere) -> dict[str, Any]:
    d = 2.0 * sphere.radius_mm / MM_PER_M
    return {"pose": {"position": _vector3(sphere.centre_mm), "orientation": _IDENTITY},
            "size": {"x": d, "y": d, "z": d}, "color": colour(sphere.colour)}


def _line(points_mm: Iterable[Iterable[float]], thickness_mm: float, rgb: Colour,
          opacity: float = 1.0) -> dict[str, Any]:
    return {"type": _LINE_STRIP, "pose": {"position": _vector3((0, 0, 0)),
                                          "orientation": _IDENTITY},
            "thickness": thickness_mm / MM_PER_M, "scale_invariant": False,
            "points": [_vector3(p) for p in points_mm], "color": colour(rgb, opacity),
            "colors": [], "indices": []}


def _arrow(arrow: Arrow) -> list[dict[str, Any]]:
    """An arrow along Foxglove's x, its head inside its length; none of no length."""
    if arrow.length_mm <= 1e-9:
        return []
    head_mm = min(ARROW_HEAD_LENGTH_MM, arrow.length_mm)
    return [{
        "pose": {"position": _vector3(arrow.start_mm),
                 "orientation": _rotation_from(np.array([1.0, 0.0, 0.0]),
                                               (arrow.end_mm - arrow.start_mm)
                                               / arrow.length_mm)},
        "shaft_length": (arrow.length_mm - head_mm) / MM_PER_M,
        "shaft_diameter": 2 * ARROW_SHAFT_RADIUS_MM / MM_PER_M,
        "head_length": head_mm / MM_PER_M,
        "head_diameter": 2 * ARROW_HEAD_RADIUS_MM / MM_PER_M,
        "color": colour(arrow.colour)}]


def _text(label: Label) -> dict[str, Any]:
    """A label's text, in its marker's colour (Foxglove has no anchor: it stands at the
    leader line's end)."""
    return {"pose": {"position": _vector3(label.text_mm), "orientation": _IDENTITY},
            "billboard": True, "font_size": LABEL_HEIGHT_MM / MM_PER_M,
            "scale_invariant": False, "color": colour(label.colour), "text": label.text}


def _entity(entity_id: str, stamp: dict[str, int], frame_id: str = "base",
            **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": stamp, "frame_id": frame_id, "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": frame_id != "base",
        "metadata": [],
    }
    for kind in _PRIMITIVES:
        entity[kind] = primitives.get(kind, [])
    return entity


class SceneGeometry:
    """Turns a sample dict (`Sample.to_dict()`) into Foxglove 3D messages; `beta_mN` and
    `c_mN` (the thresholds in force: the writer follows the recorded changes) colour the
    force arrow."""

    def __init__(self, scenario_raw: dict[str, Any], beta_mN: float, c_mN: float) -> None:
        eye = build_scenario(scenario_raw).plant.eye
        self.eye_centre_mm = np.asarray(eye.centre_mm, dtype=float)
        self.eye_radius_mm = float(eye.radius_mm)
        self.trocar_rest_mm = np.asarray(eye.trocar_mm, dtype=float)
        self.beta_mN = beta_mN
        self.c_mN = c_mN

    def transforms(self, sample: dict[str, Any], log_time_ns: int) -> list[dict[str, Any]]:
        stamp = _timestamp(log_time_ns)
        axis = np.asarray(sample["tool_axis"], dtype=float)
        return [
            {"timestamp": stamp, "parent_frame_id": "base", "child_frame_id": "tool",
             "translation": _vector3(sample["gimbal_a_mm"]),
             "rotation": _rotation_from(np.array([0.0, 0.0, 1.0]), axis)},
            {"timestamp": stamp, "parent_frame_id": "base", "child_frame_id": "eye",
             "translation": _vector3(self.eye_centre_mm),
             "rotation": _quaternion(np.eye(3) if sample["eye_rotation"] is None  # robot
                                     else np.asarray(sample["eye_rotation"]))},
        ]

    def scene(self, sample: dict[str, Any], log_time_ns: int) -> dict[str, Any]:
        stamp = _timestamp(log_time_ns)
        force = sample["force_mN"]
        markers = twin_markers(
            rcm_point_mm=sample["rcm_point_mm"], pivot_mm=sample["pivot_mm"],
            trocar_mm=sample["trocar_mm"], trocar_rest_mm=self.trocar_rest_mm,
            eye_centre_mm=self.eye_centre_mm, gimbal_a_mm=sample["gimbal_a_mm"],
            tool_axis=sample["tool_axis"], force_xyz_mN=(force["x"], force["y"], force["z"]),
            force_norm_mN=float(force["norm"]), beta_mN=self.beta_mN, c_mN=self.c_mN)
        r = self.eye_radius_mm * 1.002
        cannula_d = 2 * CANNULA_RADIUS_MM / MM_PER_M
        return {"deletions": [], "entities": [
            _entity("eye", stamp, "eye", spheres=[{
                "pose": {"position": _vector3((0, 0, 0)), "orientation": _IDENTITY},
                "size": {k: 2 * self.eye_radius_mm / MM_PER_M for k in "xyz"},
                "color": colour(EYE_COLOUR, EYE_OPACITY)}],
                lines=[_line(circle_points(r, 2), 0.1, EYE_LINE_COLOUR),
                       _line(circle_points(r, 0), 0.1, EYE_LINE_COLOUR)]),
            _entity("tool", stamp, lines=[
                _line((sample["gimbal_a_mm"], sample["tip_mm"]), 2 * TOOL_RADIUS_MM,
                      TOOL_COLOUR)]),
            _entity("cannula", stamp, cylinders=[{
                "pose": {"position": _vector3(markers.trocar_mm),
                         "orientation": _rotation_from(np.array([0.0, 0.0, 1.0]),
                                                       markers.cannula_axis)},
                "size": {"x": cannula_d, "y": cannula_d, "z": CANNULA_LENGTH_MM / MM_PER_M},
                "bottom_scale": 1.0, "top_scale": 1.0,
                "color": colour(CANNULA_COLOUR, CANNULA_OPACITY)}]),
            _entity("trocar_centre", stamp, spheres=[_sphere(markers.trocar_centre)]),
            _entity("rcm_point", stamp, spheres=[_sphere(markers.rcm)]),
            _entity("pivot", stamp, spheres=[] if markers.pivot is None else [
                _sphere(markers.pivot)]),
            _entity("force", stamp, arrows=_arrow(markers.force)),
            _entity("force_scale", stamp, arrows=_arrow(markers.force_scale)),
            _entity("labels", stamp, texts=[_text(label) for label in markers.labels],
                    lines=[_line((label.at_mm, label.text_mm), LEADER_THICKNESS_MM,
                                 label.colour) for label in markers.labels]),
        ]}
