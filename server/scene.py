"""The viser digital twin and control panel, updated from the loop's samples.

Scene (millimetres, base frame, z up; the camera starts framed on the trocar):
the HPSM stages and tool (the package's URDF through ViserUrdf, scaled from metres),
the eye (translucent sphere with an equator and a meridian so its rotation shows), the
trocar cannula, the RCM point in use (orange), the true trocar centre (green), the
effective pivot (magenta, only while the axis rotates), the force on the tool at the
trocar as an arrow coloured by threshold (green below beta, amber above beta, red above
beta + c) and a trail of where the tool axis passed the trocar.

Panel: e-stop and status first, then strategy and parameters, the virtual master and
its presets, the eye rotation, and run controls. Every control sends its change to the
loop (server/loop.py) and is re-synchronised from the loop's state, so a change made
through the API shows here and a rejected change springs back.

Threads: `ConsoleScene.start()` runs its own updater thread at `rate_hz` (30-60 Hz,
DESIGN.md section 6), separate from the control loop; viser calls the panel callbacks
on its own threads and they only queue requests on the loop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import viser
import viser.transforms as vtf
import yourdfpy
from viser.extras import ViserUrdf

from controller.kinematics import HpsmKinematics
from controller.params import STRATEGIES
from controller.simulation import Sample
from controller.twin.eye import EyeParams
from server.loop import MASTER_MAX_INSERTION_MM_S, ControlLoop, LoopStatus
from server.stream import SampleBuffer

log = logging.getLogger(__name__)

MM_PER_M = 1000.0
# Force arrow length per unit force (mm per mN): 1 N draws a 15 mm arrow.
ARROW_MM_PER_MN = 0.015
MARKER_RADIUS_MM = 0.45
# A control the operator touched this recently is left alone by the re-synchronisation,
# so that it cannot overwrite a change whose request is still on its way to the loop.
OPERATOR_HOLD_S = 0.3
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


@dataclass
class _Binding:
    """A panel input kept in step with one value of the loop's state."""

    handle: Any
    read: Callable[[LoopStatus], Any]
    pending: Future[Any] | None = field(default=None)


class ConsoleScene:
    """Builds the scene and panel on `server` and keeps them up to date."""

    def __init__(self, server: viser.ViserServer, loop: ControlLoop, robot: HpsmKinematics,
                 eye: EyeParams, rate_hz: float = 30.0) -> None:
        if not 1.0 <= rate_hz <= 120.0:
            raise ValueError(f"scene rate must be in [1, 120] Hz, got {rate_hz}")
        self.server = server
        self.loop = loop
        self.robot = robot
        self.eye = eye
        self.rate_hz = rate_hz
        self.buffer: SampleBuffer[Sample] = loop.subscribe("scene", maxlen=64)
        self._trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._last_step = -1
        self._frames = 0
        # The joints (mm) of the pose on display, for status and tests.
        self.displayed_q_mm: np.ndarray | None = None
        self._bindings: list[_Binding] = []
        # Panel inputs by controller parameter name (strategy, beta_mN, ...).
        self.param_controls: dict[str, Any] = {}
        self._notice_until = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._build_scene()
        self._build_panel()

    # ---- scene -----------------------------------------------------------------------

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

    def _update_scene(self, samples: list[Sample]) -> None:
        sample = samples[-1]
        if sample.step < self._last_step:  # the twin was reset
            self._trail.clear()
        self._last_step = sample.step
        for s in samples:
            self._trail.append(axis_point_nearest(s.gimbal_a_mm, s.tool_axis, s.trocar_mm))

        status = self.loop.status
        cfg = self.robot.urdf_configuration(sample.q_mm)[self._urdf_joint_order]
        trocar = sample.trocar_mm
        centre = self.eye.centre_mm
        at_trocar = axis_point_nearest(sample.gimbal_a_mm, sample.tool_axis, trocar)
        force = np.asarray(sample.tau_xyz_mN, dtype=float)
        arrow_end = at_trocar + ARROW_MM_PER_MN * force
        if np.linalg.norm(arrow_end - at_trocar) < 1e-3:
            arrow_end = at_trocar + np.array([1e-3, 0.0, 0.0])
        colour = force_colour(sample.tau_norm_mN, status.params.beta_mN, status.params.c_mN)
        trail = np.array(self._trail)
        segments = np.stack([trail[:-1], trail[1:]], axis=1) if len(trail) > 1 else \
            np.stack([trail, trail], axis=1)

        with self.server.atomic():
            self.urdf.update_cfg(cfg)
            self.eye_frame.wxyz = vtf.SO3.from_matrix(sample.eye_rotation).wxyz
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

    # ---- panel -----------------------------------------------------------------------

    def _build_panel(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_logo=False, show_share_button=False,
                            brand_color=(30, 90, 170))
        gui.main_panel.dock_right()
        gui.set_panel_label("Control panel")
        status = self.loop.status
        params = status.params

        self.estop_button = gui.add_button("EMERGENCY STOP", color="red", icon=None,
                                           hint="latched: zero joint velocity, no learning")
        self.estop_reset_button = gui.add_button("Reset E-stop", disabled=True)
        self.status_md = gui.add_markdown("waiting for the first sample")
        self.notice_md = gui.add_markdown("", visible=False)
        self.estop_button.on_click(self._clicked(lambda: self.loop.estop(source="panel")))
        self.estop_reset_button.on_click(
            self._clicked(lambda: self.loop.estop_reset(source="panel")))

        with gui.add_folder("Strategy and parameters"):
            strategy = gui.add_dropdown("strategy", STRATEGIES, initial_value=params.strategy)
            self._bind_param(strategy, "strategy", str)
            sliders = (
                ("beta (mN)", "beta_mN", 0.0, 500.0, 5.0),
                ("c (mN)", "c_mN", 0.0, 500.0, 5.0),
                ("l_r", "l_r", 0.0, 5.0, 0.1),
                ("C (1 = 100 %)", "airs_C", 0.0, 2.0, 0.05),
                ("thetadot_max (rad/s)", "thetadot_max_rad_s", 0.0, 0.5, 0.005),
            )
            for label, name, low, high, step in sliders:
                value = float(getattr(params, name))
                handle = gui.add_slider(label, low, max(high, value), step, value)
                self._bind_param(handle, name, float)

        with gui.add_folder("Virtual master"):
            self.master_sliders = (
                gui.add_slider("theta1 rate (rad/s)", -0.1, 0.1, 0.001, 0.0),
                gui.add_slider("theta2 rate (rad/s)", -0.1, 0.1, 0.001, 0.0),
                gui.add_slider("insertion (mm/s)", -1.0, 1.0, 0.01, 0.0),
            )
            readers = (lambda s: float(s.master.theta_rad_s[0]),
                       lambda s: float(s.master.theta_rad_s[1]),
                       lambda s: float(s.master.insertion_mm_s))
            for handle, read in zip(self.master_sliders, readers, strict=True):
                binding = _Binding(handle, read)
                self._bindings.append(binding)
                handle.on_update(self._master_changed(binding))
            stop = gui.add_button("Stop master")
            stop.on_click(self._clicked(lambda: self.loop.set_master(0.0, 0.0, 0.0, "panel")))
            names = sorted(self.loop.presets)
            if names:
                labels = {"signal-set": "Paper signal set", "sweep": "Sweep"}
                group = gui.add_button_group("presets", [labels.get(n, n) for n in names])
                by_label = {labels.get(n, n): n for n in names}
                group.on_click(lambda event: self._report(
                    self.loop.play_preset(by_label[event.target.value], "panel")))

        with gui.add_folder("Eye"):
            self.eye_angle = gui.add_slider("angle (deg)", -30.0, 30.0, 1.0, 10.0)
            self.eye_axis = gui.add_vector3("axis (base frame)", (0.0, 1.0, 0.0), step=0.1)
            self.eye_duration = gui.add_number("duration (s)", 0.5, min=0.0, max=30.0,
                                               step=0.1)
            rotate = gui.add_button("Rotate eye")
            rotate.on_click(self._clicked(lambda: self.loop.rotate_eye(
                math.radians(float(self.eye_angle.value)),
                tuple(float(v) for v in self.eye_axis.value),
                float(self.eye_duration.value), source="panel")))

        with gui.add_folder("Run"):
            self.pause_button = gui.add_button("Pause")
            self.pause_button.on_click(self._clicked(lambda: self.loop.set_paused(
                not self.loop.status.paused, source="panel")))
            gui.add_button("Reset twin").on_click(
                self._clicked(lambda: self.loop.reset(source="panel")))
            gui.add_button("Reset learning").on_click(
                self._clicked(lambda: self.loop.reset_learning(source="panel")))

        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_markdown(LEGEND)

    def _bind_param(self, handle: Any, name: str, kind: type) -> None:
        binding = _Binding(handle, lambda s: getattr(s.params, name))
        self._bindings.append(binding)
        self.param_controls[name] = handle

        def changed(event: viser.GuiEvent) -> None:
            if event.client is None:  # our own re-synchronisation, not the operator
                return
            binding.pending = self._report(
                self.loop.set_params({name: kind(handle.value)}, source="panel"))

        handle.on_update(changed)

    def _master_changed(self, binding: _Binding) -> Callable[[viser.GuiEvent], None]:
        def changed(event: viser.GuiEvent) -> None:
            if event.client is None:
                return
            theta1, theta2, insertion = (float(h.value) for h in self.master_sliders)
            insertion = max(-MASTER_MAX_INSERTION_MM_S, min(MASTER_MAX_INSERTION_MM_S,
                                                            insertion))
            binding.pending = self._report(
                self.loop.set_master(theta1, theta2, insertion, source="panel"))
        return changed

    def _clicked(self, request: Callable[[], Future[Any]]) -> Callable[[Any], None]:
        def on_click(event: Any) -> None:
            self._report(request())
        return on_click

    def _report(self, future: Future[Any]) -> Future[Any]:
        """Show a rejected request in the panel for a few seconds."""
        def done(f: Future[Any]) -> None:
            exc = f.exception()
            if exc is not None:
                self.notice_md.content = f"**Rejected:** {exc}"
                self.notice_md.visible = True
                self._notice_until = time.monotonic() + 6.0
        future.add_done_callback(done)
        return future

    def _sync_panel(self, sample: Sample | None) -> None:
        status = self.loop.status
        now = time.time()  # viser stamps handles with time.time()
        for binding in self._bindings:
            if binding.pending is not None and not binding.pending.done():
                continue
            binding.pending = None
            if now - binding.handle.update_timestamp < OPERATOR_HOLD_S:
                continue
            value = binding.read(status)
            handle = binding.handle
            if isinstance(value, float):
                if math.isclose(float(handle.value), value, rel_tol=0, abs_tol=1e-9):
                    continue
                if value > handle.max:
                    handle.max = value
                if value < handle.min:
                    handle.min = value
            elif handle.value == value:
                continue
            handle.value = value
        self.estop_reset_button.disabled = not status.estop
        self.pause_button.label = "Resume" if status.paused else "Pause"
        if self.notice_md.visible and time.monotonic() > self._notice_until:
            self.notice_md.visible = False
        if sample is not None:
            self.status_md.content = self._status_text(sample, status)

    def _status_text(self, sample: Sample, status: LoopStatus) -> str:
        stats = self.loop.stats()
        lines = []
        if status.estop:
            lines.append("**EMERGENCY STOP LATCHED**: zero joint velocity, no learning")
        if status.paused:
            lines.append("**Paused**")
        preset = f" · preset **{status.preset}**" if status.preset else ""
        lines.append(f"strategy **{sample.strategy}** · module **{sample.module}**{preset}")
        lines.append(f"|tau| **{sample.tau_norm_mN:.0f} mN** (beta {status.params.beta_mN:g}"
                     f", beta + c {status.params.beta_mN + status.params.c_mN:g})")
        lines.append(f"t {sample.t_s:.2f} s · loop {stats['rate_hz']:.0f} Hz"
                     f" (period {self.loop.period_s * 1000:g} ms)")
        return "  \n".join(lines)

    # ---- updater thread --------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("scene updater already started")
        self._thread = threading.Thread(target=self._run, name="scene-updater", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self.loop.remove_sink(self.buffer)

    def update(self) -> None:
        """One frame: poses from the newest samples; the panel every third frame."""
        samples = self.buffer.drain()
        if samples:
            self._update_scene(samples)
        if self._frames % 3 == 0:
            self._sync_panel(samples[-1] if samples else self.loop.latest)
        self._frames += 1

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            try:
                self.update()
            except Exception:  # the scene must not take the console down with it
                log.exception("scene update failed")
            deadline += period
            delay = deadline - time.monotonic()
            if delay < 0:
                deadline = time.monotonic()
            elif self._stop.wait(delay):
                break
