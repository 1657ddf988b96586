"""The twin in viser's 3D scene (millimetres, base frame, z up).

The HPSM stages and tool (the package's URDF through ViserUrdf, scaled from metres),
the eye (a translucent sphere with an equator and a meridian, so that its rotation
shows), the trocar cannula, the RCM point in use, the true trocar centre, the effective
pivot (while the axis rotates), the force on the tool at the trocar as an arrow coloured
by beta and beta + c, a reference arrow of 100 mN beside it, a trail of where the tool
axis passed the trocar, and the path of the RCM point in use (which moves in the
rcm-shift module). The markers and the scale carry labels (sessions.scene `Label`) laid
out for the trocar close-up (`camera_views`); `LEGEND` says the rest in the panel.
"""

from __future__ import annotations

import time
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
from server.web.camera_views import (
    TROCAR_CLOSE_UP,
    WHOLE_VIEW,
    CameraView,
    point_camera,
    trocar_close_up,
    whole_view,
)
from sessions.player import PlayerFrame
from sessions.reader import sample_from_dict
from sessions.scene import (
    ARROW_HEAD_LENGTH_MM,
    ARROW_HEAD_RADIUS_MM,
    ARROW_SHAFT_RADIUS_MM,
    CANNULA_COLOUR,
    CANNULA_LENGTH_MM,
    CANNULA_OPACITY,
    CANNULA_RADIUS_MM,
    COLOUR_BELOW_BETA,
    COLOUR_FORCE_SCALE,
    COLOUR_PIVOT,
    COLOUR_RCM,
    COLOUR_TRAIL,
    COLOUR_TROCAR_CENTRE,
    EYE_COLOUR,
    EYE_LINE_COLOUR,
    EYE_OPACITY,
    LABEL_HEIGHT_MM,
    MARKER_RADIUS_MM,
    MM_PER_M,
    PIVOT_RADIUS_MM,
    Label,
    axis_point_nearest,
    circle_points,
    twin_markers,
)

# How many of the tool axis's recent passes at the trocar the trail shows.
TRAIL_POINTS = 600
# How many of the RCM point's recent places its path shows, and how far (mm) it must
# move to make a new one.
RCM_PATH_POINTS = 600
RCM_PATH_STEP_MM = 1e-3
# The labels, their leaders, the trail and the RCM point's path are redrawn at most this
# often (s), the robot, the eye and the markers at every update: in a software-rendered
# browser, applying them at the scene's 30 Hz held the page (docs/modules.md, "3D view").
DECOR_PERIOD_S = 0.1
# viser draws a label's text dark on a light box, in no colour of its own: the leader
# line carries the marker's colour (on screen: 3 px, thicker than Foxglove's in mm).
LEADER_THICKNESS_PX = 3.0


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


def _circle(radius_mm: float, normal_axis: int) -> np.ndarray:
    """Line segments (n, 2, 3) of a circle about the origin, normal to a base axis."""
    ring = circle_points(radius_mm, normal_axis)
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
        self._rcm_path: deque[np.ndarray] = deque(maxlen=RCM_PATH_POINTS)
        self._last_step = -1
        self._decor_drawn_s = -float("inf")  # time.monotonic() of the last decor drawn
        # (labels, trail, RCM path) of the pose on display, not drawn yet (`settle`).
        self._pending_decor: tuple[tuple[Label, ...], np.ndarray, np.ndarray] | None = None
        # The joints (mm) of the pose on display, for status and tests.
        self.displayed_q_mm: np.ndarray | None = None
        # (session id, sample index) of the replayed pose on display; None when live.
        self.displayed_replay: tuple[str, int] | None = None
        # Where the trocar is drawn (mm): the close-up looks at it.
        self.displayed_trocar_mm = np.asarray(eye.trocar_mm, dtype=float)
        # The labels on display, by `Label.name`.
        self.labels: dict[str, Any] = {}
        self._build_scene()

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        trocar = np.asarray(self.eye.trocar_mm, dtype=float)
        centre = self.eye.centre_mm
        point_camera(self.server.initial_camera,
                     whole_view(centre, self.eye.radius_mm, trocar))

        self.urdf = ViserUrdf(self.server, load_urdf_for_display(self.robot.urdf_path),
                              scale=MM_PER_M, root_node_name="/hpsm")
        self._urdf_joint_order = [self.robot.urdf_joint_names.index(name)
                                  for name in self.urdf.get_actuated_joint_names()]

        r = self.eye.radius_mm
        self.eye_frame = scene.add_frame("/eye", show_axes=False, position=tuple(centre))
        scene.add_icosphere("/eye/globe", radius=r, color=EYE_COLOUR, opacity=EYE_OPACITY,
                            subdivisions=4, cast_shadow=False, receive_shadow=False)
        scene.add_line_segments("/eye/equator", _circle(r * 1.002, 2), EYE_LINE_COLOUR,
                                thickness=1.5, thickness_units="screen")
        scene.add_line_segments("/eye/meridian", _circle(r * 1.002, 0), EYE_LINE_COLOUR,
                                thickness=1.5, thickness_units="screen")
        outward = trocar - centre
        self.cannula = scene.add_cylinder(
            "/trocar/cannula", radius=CANNULA_RADIUS_MM, height=CANNULA_LENGTH_MM,
            color=CANNULA_COLOUR, opacity=CANNULA_OPACITY,
            position=tuple(trocar), wxyz=rotation_z_to(outward))
        self.trocar_centre = scene.add_icosphere(
            "/markers/trocar_centre", radius=MARKER_RADIUS_MM, color=COLOUR_TROCAR_CENTRE,
            position=tuple(trocar))
        self.rcm_marker = scene.add_icosphere(
            "/markers/rcm_in_use", radius=MARKER_RADIUS_MM, color=COLOUR_RCM,
            position=tuple(trocar + np.array([0.0, 0.0, 1.0])))
        self.pivot_marker = scene.add_icosphere(
            "/markers/effective_pivot", radius=PIVOT_RADIUS_MM, color=COLOUR_PIVOT,
            visible=False)
        self.force_arrow = scene.add_arrows(
            "/markers/force", np.array([[trocar, trocar + np.array([1e-3, 0, 0])]]),
            COLOUR_BELOW_BETA, shaft_radius=ARROW_SHAFT_RADIUS_MM,
            head_radius=ARROW_HEAD_RADIUS_MM, head_length=ARROW_HEAD_LENGTH_MM)
        self.force_scale = scene.add_arrows(
            "/markers/force_scale", np.array([[trocar, trocar + np.array([1.5, 0, 0])]]),
            COLOUR_FORCE_SCALE, shaft_radius=ARROW_SHAFT_RADIUS_MM,
            head_radius=ARROW_HEAD_RADIUS_MM, head_length=ARROW_HEAD_LENGTH_MM)
        self.leaders = scene.add_line_segments(
            "/labels/leaders", np.zeros((1, 2, 3)) + trocar, COLOUR_FORCE_SCALE,
            thickness=LEADER_THICKNESS_PX, thickness_units="screen")
        self.trail = scene.add_line_segments(
            "/markers/trail", np.zeros((1, 2, 3)) + trocar, COLOUR_TRAIL, thickness=3.0,
            thickness_units="screen")
        self.rcm_path = scene.add_line_segments(
            "/markers/rcm_path", np.zeros((1, 2, 3)) + trocar, COLOUR_RCM, thickness=2.0,
            thickness_units="screen")

    def camera_views(self) -> dict[str, CameraView]:
        """The camera presets, by the panel's names, at the trocar on display."""
        return {TROCAR_CLOSE_UP: trocar_close_up(self.displayed_trocar_mm),
                WHOLE_VIEW: whole_view(self.eye.centre_mm, self.eye.radius_mm,
                                       self.eye.trocar_mm)}

    def _show_labels(self, labels: tuple[Label, ...]) -> None:
        """The labels and their leader lines (each in its marker's colour); a label not
        in `labels` (the pivot's, while it is not drawn) is hidden."""
        shown = {label.name for label in labels}
        for name, handle in self.labels.items():
            handle.visible = name in shown
        for label in labels:
            handle = self.labels.get(label.name)
            if handle is None:
                self.labels[label.name] = self.server.scene.add_label(
                    f"/labels/{label.name}", label.text, position=tuple(label.text_mm),
                    font_size_mode="scene", font_scene_height=LABEL_HEIGHT_MM,
                    anchor=label.anchor)  # type: ignore[arg-type]
                continue
            if handle.text != label.text:
                handle.text = label.text
            handle.position = tuple(label.text_mm)
        self.leaders.points = np.array([[label.at_mm, label.text_mm] for label in labels],
                                       dtype=np.float32)
        self.leaders.colors = np.array([[label.colour, label.colour] for label in labels],
                                       dtype=np.uint8)

    def show_live(self, samples: list[Sample], beta_mN: float, c_mN: float) -> None:
        """Pose the twin with the newest live samples (the trail takes all of them);
        beta and c colour the force arrow."""
        if self.displayed_replay is not None:  # back from a replay
            self._forget()
            self.displayed_replay = None
        sample = samples[-1]
        if sample.step < self._last_step:  # the twin was reset
            self._forget()
        self._last_step = sample.step
        for s in samples:
            self._remember(s.gimbal_a_mm, s.tool_axis, s.trocar_mm, s.rcm_point_mm)
        self._draw(sample, beta_mN, c_mN)

    def show_replay(self, shown: PlayerFrame) -> None:
        """Pose the twin with the replayed sample; the trail follows the recording."""
        frame = shown.frame
        if frame.seeked or self.displayed_replay is None:
            self._forget()
        new = frame.new_samples[-TRAIL_POINTS:]
        if not new and self.displayed_replay == (shown.session_id, frame.index):
            self.settle()  # paused: nothing moved
            return
        for d in new:
            if d["step"] < self._last_step:  # a reset during the recording
                self._forget()
            self._last_step = d["step"]
            self._remember(np.asarray(d["gimbal_a_mm"], dtype=float),
                           np.asarray(d["tool_axis"], dtype=float), d["trocar_mm"],
                           np.asarray(d["rcm_point_mm"], dtype=float))
        params = shown.params
        self._draw(sample_from_dict(frame.sample), float(params.get("beta_mN", 0.0)),
                   float(params.get("c_mN", 0.0)))
        self.displayed_replay = (shown.session_id, frame.index)

    def settle(self) -> None:
        """Draw the labels, leaders, trail and RCM point's path of the pose on display,
        if the last draw left them for later (DECOR_PERIOD_S)."""
        if self._pending_decor is None:
            return
        labels, trail, rcm_path = self._pending_decor
        self._pending_decor = None
        self._decor_drawn_s = time.monotonic()
        with self.server.atomic():
            self._show_labels(labels)
            self.trail.points = trail
            self.rcm_path.points = rcm_path

    def _forget(self) -> None:
        """Clear the trail and the RCM point's path (a reset, a seek, live again)."""
        self._trail.clear()
        self._rcm_path.clear()
        self._last_step = -1
        self._decor_drawn_s = -float("inf")

    def _remember(self, gimbal_a_mm: np.ndarray, tool_axis: np.ndarray, trocar_mm: Any,
                  rcm_point_mm: np.ndarray) -> None:
        """Add one sample to the trail, and to the RCM point's path if it moved."""
        self._trail.append(axis_point_nearest(gimbal_a_mm, tool_axis,
                                              self._trocar_of(trocar_mm)))
        if not self._rcm_path or float(np.linalg.norm(
                rcm_point_mm - self._rcm_path[-1])) >= RCM_PATH_STEP_MM:
            self._rcm_path.append(np.asarray(rcm_point_mm, dtype=float))

    def _trocar_of(self, trocar_mm: Any) -> np.ndarray:
        """A sample's trocar (mm), or the eye's rest trocar for a robot's sample (None:
        only the twin knows where the trocar is)."""
        return np.asarray(self.eye.trocar_mm if trocar_mm is None else trocar_mm,
                          dtype=float)

    def _draw(self, sample: Sample, beta_mN: float, c_mN: float) -> None:
        cfg = self.robot.urdf_configuration(sample.q_mm)[self._urdf_joint_order]
        markers = twin_markers(
            rcm_point_mm=sample.rcm_point_mm, pivot_mm=sample.pivot_mm,
            trocar_mm=sample.trocar_mm, trocar_rest_mm=self.eye.trocar_mm,
            eye_centre_mm=self.eye.centre_mm, gimbal_a_mm=sample.gimbal_a_mm,
            tool_axis=sample.tool_axis, force_xyz_mN=sample.tau_xyz_mN,
            force_norm_mN=sample.tau_norm_mN, beta_mN=beta_mN, c_mN=c_mN)
        force = markers.force
        start = force.start_mm
        # viser cannot draw an arrow of no length: a thousandth of a mm stands for none.
        end = force.end_mm if force.length_mm >= 1e-3 else start + np.array([1e-3, 0, 0])
        trail = _segments(self._trail, start)
        rcm_path = _segments(self._rcm_path, markers.rcm.centre_mm)

        with self.server.atomic():
            self.urdf.update_cfg(cfg)
            self.eye_frame.wxyz = vtf.SO3.from_matrix(
                np.eye(3) if sample.eye_rotation is None else sample.eye_rotation).wxyz
            self.cannula.position = tuple(markers.trocar_mm)
            self.cannula.wxyz = rotation_z_to(markers.cannula_axis)
            self.trocar_centre.position = tuple(markers.trocar_centre.centre_mm)
            self.rcm_marker.position = tuple(markers.rcm.centre_mm)
            if markers.pivot is not None:
                self.pivot_marker.position = tuple(markers.pivot.centre_mm)
            self.pivot_marker.visible = markers.pivot is not None
            self.force_arrow.points = np.array([[start, end]], dtype=np.float32)
            self.force_arrow.colors = np.array(force.colour, dtype=np.uint8)
            scale = markers.force_scale
            self.force_scale.points = np.array([[scale.start_mm, scale.end_mm]],
                                               dtype=np.float32)
            self._pending_decor = (markers.labels, trail, rcm_path)
            if time.monotonic() - self._decor_drawn_s >= DECOR_PERIOD_S or \
                    len(markers.labels) != sum(h.visible for h in self.labels.values()):
                self.settle()
        self.displayed_q_mm = sample.q_mm
        self.displayed_trocar_mm = markers.trocar_mm


def _segments(points: deque[np.ndarray], only: np.ndarray) -> np.ndarray:
    """Line segments (n, 2, 3) through `points`, float32; one of no length at `only`
    while there are fewer than two."""
    if len(points) < 2:
        return np.stack([only, only])[None, :, :].astype(np.float32)
    path = np.array(points)
    return np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
