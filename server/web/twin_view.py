"""The twin in viser's 3D scene (millimetres, base frame, z up).

The HPSM stages and tool (the package's URDF through ViserUrdf, scaled from metres),
the eye (a translucent sphere with an equator and a meridian, so that its rotation
shows), the trocar cannula, the RCM point in use, the true trocar centre, the effective
pivot (while the axis rotates), the force on the tool at the trocar as an arrow coloured
by beta and beta + c, and a trail of where the tool axis passed the trocar. `LEGEND`
says so in the panel.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import viser
import viser.transforms as vtf
import yourdfpy
from viser.extras import ViserUrdf

from controller.kinematics import HpsmKinematics
from controller.simulation import Sample
from controller.twin.eye import EyeParams
from sessions.player import PlayerFrame
from sessions.reader import sample_from_dict

MM_PER_M = 1000.0
# Force arrow length per unit force (mm per mN): 1 N draws a 15 mm arrow.
ARROW_MM_PER_MN = 0.015
MARKER_RADIUS_MM = 0.45
TRAIL_POINTS = 600

COLOUR_BELOW_BETA = (46, 160, 67)
COLOUR_ABOVE_BETA = (230, 160, 20)
COLOUR_ABOVE_BETA_C = (215, 40, 40)
COLOUR_RCM = (255, 130, 0)
COLOUR_TROCAR_CENTRE = (20, 170, 60)
COLOUR_PIVOT = (200, 40, 200)
COLOUR_TRAIL = (40, 90, 220)

LEGEND = (
    "**Scene** (mm): orange: RCM point in use; green: true trocar centre; magenta: "
    "effective pivot; arrow: force on the tool at the trocar (green < beta < amber < "
    "beta + c < red); blue: trail of the tool axis at the trocar.\n\n"
    "**Keyboard** (console page): arrows: theta1 / theta2; W / S: insert / retract; "
    "release to stop; Esc: emergency stop."
)


def force_colour(force_mN: float, beta_mN: float, c_mN: float) -> tuple[int, int, int]:
    """The arrow's colour for |tau| against the thresholds beta and beta + c."""
    if force_mN > beta_mN + c_mN:
        return COLOUR_ABOVE_BETA_C
    if force_mN > beta_mN:
        return COLOUR_ABOVE_BETA
    return COLOUR_BELOW_BETA


def axis_point_nearest(gimbal_a_mm: np.ndarray, axis: np.ndarray,
                       point_mm: np.ndarray) -> np.ndarray:
    """The point of the tool axis (A, t) nearest to point_mm (mm, base frame)."""
    return gimbal_a_mm + float((point_mm - gimbal_a_mm) @ axis) * axis


def rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """wxyz of a rotation that takes +z to the unit vector `direction`."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return vtf.SO3.from_matrix(np.column_stack([x, y, z])).wxyz


def load_urdf_for_display(path: Path) -> yourdfpy.URDF:
    """The URDF with its primitive shapes turned into plain coloured meshes.

    ViserUrdf scales each visual before exporting it; for yourdfpy's primitive
    cylinders that regenerates the geometry while keeping the old per-face colours,
    and the export then fails on the mismatch. Plain meshes with one colour each
    (the URDF material's) scale cleanly.
    """
    urdf = yourdfpy.URDF.load(path, build_scene_graph=True, load_meshes=True)
    for name, mesh in list(urdf.scene.geometry.items()):
        colour = mesh.visual.main_color
        urdf.scene.geometry[name] = trimesh.Trimesh(
            np.array(mesh.vertices), np.array(mesh.faces),
            face_colors=np.tile(colour, (len(mesh.faces), 1)), process=False)
    return urdf


def _circle(radius: float, normal_axis: int, n: int = 72) -> np.ndarray:
    """Line segments (n, 2, 3) of a circle about the origin, normal to a base axis."""
    angles = np.linspace(0.0, 2.0 * np.pi, n + 1)
    ring = np.zeros((n + 1, 3))
    a, b = [i for i in range(3) if i != normal_axis]
    ring[:, a] = radius * np.cos(angles)
    ring[:, b] = radius * np.sin(angles)
    return np.stack([ring[:-1], ring[1:]], axis=1)


class TwinView:
    """Builds the twin on `server`'s scene and poses it, live or replayed (call its
    `show_` methods on viser's event loop, one caller at a time)."""

    def __init__(self, server: viser.ViserServer, robot: HpsmKinematics,
                 eye: EyeParams) -> None:
        self.server = server
        self.robot = robot
        self.eye = eye
        self._trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._last_step = -1
        # The joints (mm) of the pose on display, for status and tests.
        self.displayed_q_mm: np.ndarray | None = None
        # (session id, sample index) of the replayed pose on display; None when live.
        self.displayed_replay: tuple[str, int] | None = None
        self._build_scene()

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        trocar = np.asarray(self.eye.trocar_mm, dtype=float)
        centre = self.eye.centre_mm
        camera = self.server.initial_camera
        camera.look_at = tuple(trocar)
        camera.position = tuple(trocar + np.array([27.0, -37.0, 14.0]))
        camera.near = 0.5
        camera.far = 5000.0

        self.urdf = ViserUrdf(self.server, load_urdf_for_display(self.robot.urdf_path),
                              scale=MM_PER_M, root_node_name="/hpsm")
        self._urdf_joint_order = [self.robot.urdf_joint_names.index(name)
                                  for name in self.urdf.get_actuated_joint_names()]

        r = self.eye.radius_mm
        self.eye_frame = scene.add_frame("/eye", show_axes=False, position=tuple(centre))
        scene.add_icosphere("/eye/globe", radius=r, color=(235, 215, 205), opacity=0.35,
                            subdivisions=4, cast_shadow=False, receive_shadow=False)
        scene.add_line_segments("/eye/equator", _circle(r * 1.002, 2), (150, 110, 100),
                                thickness=1.5, thickness_units="screen")
        scene.add_line_segments("/eye/meridian", _circle(r * 1.002, 0), (150, 110, 100),
                                thickness=1.5, thickness_units="screen")
        outward = trocar - centre
        self.cannula = scene.add_cylinder(
            "/trocar/cannula", radius=0.6, height=3.0, color=(120, 120, 130), opacity=0.6,
            position=tuple(trocar), wxyz=rotation_z_to(outward))
        self.trocar_centre = scene.add_icosphere(
            "/markers/trocar_centre", radius=MARKER_RADIUS_MM, color=COLOUR_TROCAR_CENTRE,
            position=tuple(trocar))
        self.rcm_marker = scene.add_icosphere(
            "/markers/rcm_in_use", radius=MARKER_RADIUS_MM, color=COLOUR_RCM,
            position=tuple(trocar + np.array([0.0, 0.0, 1.0])))
        self.pivot_marker = scene.add_icosphere(
            "/markers/effective_pivot", radius=0.8 * MARKER_RADIUS_MM, color=COLOUR_PIVOT,
            visible=False)
        self.force_arrow = scene.add_arrows(
            "/markers/force", np.array([[trocar, trocar + np.array([1e-3, 0, 0])]]),
            COLOUR_BELOW_BETA, shaft_radius=0.18, head_radius=0.45, head_length=0.9)
        self.trail = scene.add_line_segments(
            "/markers/trail", np.zeros((1, 2, 3)) + trocar, COLOUR_TRAIL, thickness=3.0,
            thickness_units="screen")

    def show_live(self, samples: list[Sample], beta_mN: float, c_mN: float) -> None:
        """Pose the twin with the newest live samples (the trail takes all of them);
        beta and c colour the force arrow."""
        if self.displayed_replay is not None:  # back from a replay
            self._trail.clear()
            self._last_step = -1
            self.displayed_replay = None
        sample = samples[-1]
        if sample.step < self._last_step:  # the twin was reset
            self._trail.clear()
        self._last_step = sample.step
        for s in samples:
            self._trail.append(axis_point_nearest(s.gimbal_a_mm, s.tool_axis,
                                                  self._trocar_of(s.trocar_mm)))
        self._draw(sample, beta_mN, c_mN)

    def show_replay(self, shown: PlayerFrame) -> None:
        """Pose the twin with the replayed sample; the trail follows the recording."""
        frame = shown.frame
        if frame.seeked or self.displayed_replay is None:
            self._trail.clear()
            self._last_step = -1
        new = frame.new_samples[-TRAIL_POINTS:]
        if not new and self.displayed_replay == (shown.session_id, frame.index):
            return  # paused: nothing moved
        for d in new:
            if d["step"] < self._last_step:  # a reset during the recording
                self._trail.clear()
            self._last_step = d["step"]
            self._trail.append(axis_point_nearest(np.asarray(d["gimbal_a_mm"], dtype=float),
                                                  np.asarray(d["tool_axis"], dtype=float),
                                                  self._trocar_of(d["trocar_mm"])))
        params = shown.params
        self._draw(sample_from_dict(frame.sample), float(params.get("beta_mN", 0.0)),
                   float(params.get("c_mN", 0.0)))
        self.displayed_replay = (shown.session_id, frame.index)

    def _trocar_of(self, trocar_mm: Any) -> np.ndarray:
        """A sample's trocar (mm), or the eye's rest trocar for a robot's sample (None:
        only the twin knows where the trocar is)."""
        return np.asarray(self.eye.trocar_mm if trocar_mm is None else trocar_mm,
                          dtype=float)

    def _draw(self, sample: Sample, beta_mN: float, c_mN: float) -> None:
        cfg = self.robot.urdf_configuration(sample.q_mm)[self._urdf_joint_order]
        trocar = self._trocar_of(sample.trocar_mm)
        centre = self.eye.centre_mm
        at_trocar = axis_point_nearest(sample.gimbal_a_mm, sample.tool_axis, trocar)
        force = np.asarray(sample.tau_xyz_mN, dtype=float)
        arrow_end = at_trocar + ARROW_MM_PER_MN * force
        if np.linalg.norm(arrow_end - at_trocar) < 1e-3:
            arrow_end = at_trocar + np.array([1e-3, 0.0, 0.0])
        colour = force_colour(sample.tau_norm_mN, beta_mN, c_mN)
        trail = np.array(self._trail) if self._trail else at_trocar[None, :]
        segments = np.stack([trail[:-1], trail[1:]], axis=1) if len(trail) > 1 else \
            np.stack([trail, trail], axis=1)

        with self.server.atomic():
            self.urdf.update_cfg(cfg)
            self.eye_frame.wxyz = vtf.SO3.from_matrix(
                np.eye(3) if sample.eye_rotation is None else sample.eye_rotation).wxyz
            self.cannula.position = tuple(trocar)
            self.cannula.wxyz = rotation_z_to(trocar - centre)
            self.trocar_centre.position = tuple(trocar)
            self.rcm_marker.position = tuple(sample.rcm_point_mm)
            if sample.pivot_mm is not None and np.linalg.norm(sample.pivot_mm) < 200:
                self.pivot_marker.position = tuple(sample.pivot_mm)
                self.pivot_marker.visible = True
            else:
                self.pivot_marker.visible = False
            self.force_arrow.points = np.array([[at_trocar, arrow_end]], dtype=np.float32)
            self.force_arrow.colors = np.array(colour, dtype=np.uint8)
            self.trail.points = segments.astype(np.float32)
        self.displayed_q_mm = sample.q_mm
