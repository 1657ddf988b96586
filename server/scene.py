"""The viser digital twin and control panel, updated from the loop's samples.

Scene (millimetres, base frame, z up; the camera starts framed on the trocar):
the HPSM stages and tool (the package's URDF through ViserUrdf, scaled from metres),
the eye (translucent sphere with an equator and a meridian so its rotation shows), the
trocar cannula, the RCM point in use (orange), the true trocar centre (green), the
effective pivot (magenta, only while the axis rotates), the force on the tool at the
trocar as an arrow coloured by threshold (green below beta, amber above beta, red above
beta + c) and a trail of where the tool axis passed the trocar.

Panel: e-stop and status first, then strategy and parameters, the virtual master and
its presets, the eye rotation, run controls, sessions (record, replay) and
re-simulation. Every control sends its change to the loop (server/loop.py) or to the
recording and the player (sessions/live.py, sessions/player.py) and is re-synchronised
from their state, so a change made through the API shows here and a rejected change
springs back.
With an operator token, every control but the e-stop is locked in each browser
until the token is entered there (server/auth.py `PanelAccess`).

Replay: while the player has a session on, the scene poses the twin with the replayed
samples (and the recorded beta and c colour the arrow), the status says REPLAY and of
which session, and the motion controls are disabled; the live loop keeps running
unseen. Leaving the replay shows the live twin again.

Threads: `ConsoleScene.start()` runs its own updater thread at `rate_hz` (30-60 Hz,
viser batches messages per 1/60 s), separate from the control loop; viser calls the panel
callbacks on its own threads and they only queue requests on the loop. Both read what
they show on their own thread and change the scene and panel on viser's event loop
(`ViserLoop`).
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
from server.auth import OPEN_ACCESS, OperatorAccess, PanelAccess
from server.loop import MASTER_MAX_INSERTION_MM_S, LoopStatus, command_dict
from server.loop_process import LoopProcess
from server.stream import SampleBuffer
from server.viser_loop import ViserLoop
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer, PlayerFrame
from sessions.reader import sample_from_dict
from sessions.replay import SPEEDS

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


NO_SESSIONS = "(no sessions yet)"
AS_RECORDED = "as recorded"
# How often the panel re-reads the sessions directory for its list (s).
SESSION_LIST_PERIOD_S = 5.0


def speed_label(speed: float) -> str:
    return f"{speed:g}x"


def hold_still_for_replay(loop: LoopProcess) -> None:
    """Stop the virtual master (and any preset) when a replay takes over the view: the
    operator no longer sees the live twin, so it must not keep moving."""
    status = loop.status
    if status.preset is not None or any(command_dict(status.master).values()):
        loop.set_master(0.0, 0.0, 0.0, source="replay")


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


def resim_text(resim: dict[str, Any]) -> str:
    """The panel's account of the latest re-simulation: both runs' metrics side by side."""
    status = resim.get("status")
    if status == "running":
        return "re-simulating…"
    if status == "error":
        return f"**Re-simulation failed:** {resim.get('error')}"
    if status != "done" or not resim.get("original") or not resim.get("rerun"):
        return ""
    original, rerun = resim["original"], resim["rerun"]
    # The changes hold the strategy too, when one was asked for.
    what = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in (resim.get("changes") or {}).items())
    # A bare | ends a table cell (GitHub-flavoured markdown, as viser renders): \| is one.
    rows = [("strategy", "strategy", "{}"),
            ("mean \\|tau\\| (mN)", "mean_force_mN", "{:.0f}"),
            ("peak \\|tau\\| (mN)", "peak_force_mN", "{:.0f}"),
            ("theta1 range (rad)", "theta1_range_rad", "{:.3f}"),
            ("theta2 range (rad)", "theta2_range_rad", "{:.3f}"),
            ("mean RCM error (mm)", "mean_rcm_error_mm", "{:.3f}"),
            ("learning steps", "learning_steps", "{}")]
    lines = [f"**Re-run of {resim.get('session')}** ({what or 'nothing changed'})", "",
             "| | recorded | re-run |", "|---|---|---|"]
    for label, key, form in rows:
        def cell(metrics: dict[str, Any], key: str = key, form: str = form) -> str:
            value = metrics.get(key)
            return "–" if value is None else form.format(value)
        lines.append(f"| {label} | {cell(original)} | {cell(rerun)} |")
    if resim.get("identical"):
        lines.append("\nThe re-run reproduces every recorded sample exactly.")
    return "\n".join(lines)


@dataclass(frozen=True)
class _SessionsView:
    """The sessions panel's inputs, read off viser's loop."""

    recording: dict[str, Any]  # LiveRecording.state()
    player: dict[str, Any]  # ConsolePlayer.state()
    labels: dict[str, str] | None  # the dropdown (label -> id), when re-listed


@dataclass(frozen=True)
class _PanelView:
    """A panel refresh's inputs, read off viser's loop."""

    status: LoopStatus
    status_text: str | None
    sessions: _SessionsView | None


@dataclass
class _Binding:
    """A panel input kept in step with one value of the loop's state."""

    handle: Any
    read: Callable[[LoopStatus], Any]
    pending: Future[Any] | None = field(default=None)


class ConsoleScene:
    """Builds the scene and panel on `server` and keeps them up to date."""

    def __init__(self, server: viser.ViserServer, loop: LoopProcess, robot: HpsmKinematics,
                 eye: EyeParams, rate_hz: float = 30.0,
                 recording: LiveRecording | None = None,
                 player: ConsolePlayer | None = None,
                 access: OperatorAccess = OPEN_ACCESS) -> None:
        if not 1.0 <= rate_hz <= 120.0:
            raise ValueError(f"scene rate must be in [1, 120] Hz, got {rate_hz}")
        self.server = server
        self.viser = ViserLoop(server)
        self.loop = loop
        self.robot = robot
        self.eye = eye
        self.rate_hz = rate_hz
        self.recording = recording
        self.player = player
        self.buffer: SampleBuffer[Sample] = loop.subscribe("scene", maxlen=64)
        self._trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._last_step = -1
        self._frames = 0
        # The joints (mm) of the pose on display, for status and tests.
        self.displayed_q_mm: np.ndarray | None = None
        # (session id, sample index) of the replayed pose on display; None when live.
        self.displayed_replay: tuple[str, int] | None = None
        self._session_labels: dict[str, str] = {}  # dropdown label -> session id
        self._sessions_listed_at = -math.inf
        self._timeline_touched_at = -math.inf
        self._speed_touched_at = -math.inf
        self._resim_filled_for: str | None = None
        self._resim_busy = False
        # Panel inputs that move the live twin: disabled (or hidden, for button groups,
        # which viser cannot disable) during a replay.
        self._motion_controls: list[Any] = []
        self._motion_groups: list[Any] = []
        self._bindings: list[_Binding] = []
        # Panel inputs by controller parameter name (strategy, beta_mN, ...).
        self.param_controls: dict[str, Any] = {}
        self._notice_until = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._build_scene()
        self._build_panel()
        # With an operator token, every control but the e-stop is locked for viewers
        # until they enter the token in the panel (server/auth.py).
        self.panel_access = PanelAccess(server, access, open_controls=[self.estop_button],
                                        place_after=self.estop_reset_button)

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

    def _show_live(self, samples: list[Sample]) -> None:
        """Pose the twin with the newest live samples (the trail takes all of them)."""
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
        params = self.loop.status.params
        self._draw(sample, params.beta_mN, params.c_mN)

    def _show_replay(self, shown: PlayerFrame) -> None:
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
                self._motion_groups.append(group)  # button groups cannot be disabled
            self._motion_controls.extend(self.master_sliders)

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
            self._motion_controls.append(rotate)

        with gui.add_folder("Run"):
            self.pause_button = gui.add_button("Pause")
            self.pause_button.on_click(self._clicked(lambda: self.loop.set_paused(
                not self.loop.status.paused, source="panel")))
            reset = gui.add_button("Reset twin")
            reset.on_click(self._clicked(lambda: self.loop.reset(source="panel")))
            self._motion_controls.append(reset)
            gui.add_button("Reset learning").on_click(
                self._clicked(lambda: self.loop.reset_learning(source="panel")))

        if self.recording is not None and self.player is not None:
            self._build_sessions_panel(gui)

        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_markdown(LEGEND)

    def _build_sessions_panel(self, gui: Any) -> None:
        """Record, choose a session, replay it, re-simulate it (sessions/)."""
        with gui.add_folder("Sessions"):
            self.record_label = gui.add_text("recording label", "",
                                             hint="added to the file name (optional)")
            self.record_button = gui.add_button("Start recording", color="red",
                                                hint="record the live loop to MCAP")
            self.record_button.on_click(lambda event: self._session_action(
                self._toggle_recording))
            self.record_md = gui.add_markdown("not recording")
            self.session_dropdown = gui.add_dropdown("session", (NO_SESSIONS,),
                                                     initial_value=NO_SESSIONS)
            self.replay_button = gui.add_button("Replay session", hint="show the chosen "
                                                "session instead of the live twin")
            self.replay_button.on_click(lambda event: self._session_action(
                self._start_replay))
            gui.add_button("Refresh list").on_click(
                lambda event: self._session_action(self._refresh_sessions))
            self.replay_md = gui.add_markdown("", visible=False)
            self.replay_play = gui.add_button("Play replay", visible=False)
            self.replay_play.on_click(lambda event: self._session_action(
                self._toggle_play))
            self.replay_speed = gui.add_dropdown(
                "speed", tuple(speed_label(v) for v in SPEEDS),
                initial_value=speed_label(1.0), visible=False)
            self.replay_speed.on_update(self._speed_changed)
            self.replay_time = gui.add_slider("time (s)", 0.0, 1.0, 0.01, 0.0, visible=False)
            self.replay_time.on_update(self._timeline_changed)
            self.replay_leave = gui.add_button("Leave replay (back to live)", visible=False)
            self.replay_leave.on_click(lambda event: self._session_action(self.player.stop))

        with gui.add_folder("Re-simulate", expand_by_default=False):
            gui.add_markdown("Re-run the replayed (or chosen) session's operator inputs "
                             "with other values; the page overlays the re-run's |tau|.")
            self.resim_strategy = gui.add_dropdown("strategy (re-run)",
                                                   (AS_RECORDED, *STRATEGIES),
                                                   initial_value=AS_RECORDED)
            # Not "beta (mN)" again: labels name the panel's inputs (and tests find them).
            labels = {"beta_mN": "beta (re-run, mN)", "c_mN": "c (re-run, mN)",
                      "l_r": "l_r (re-run)"}
            self.resim_inputs = {key: gui.add_number(label, 0.0, min=0.0,
                                                     step=0.1 if key == "l_r" else 5.0)
                                 for key, label in labels.items()}
            self.resim_button = gui.add_button("Re-simulate")
            self.resim_button.on_click(lambda event: self._session_action(self._resimulate))
            self.resim_md = gui.add_markdown("")
        self._refresh_sessions()

    # ---- sessions panel (callbacks run on viser's threads; they may block briefly) ----

    def _session_action(self, action: Callable[[], Any]) -> None:
        """Run a sessions request; show a refusal in the panel as the loop's are shown."""
        try:
            action()
        except Exception as exc:  # every refusal is shown; none may kill the callback
            self.viser.run(self._show_notice, f"**Rejected:** {exc}")
        sessions = self._read_sessions()
        if sessions is not None:
            self.viser.run(self._show_sessions, sessions)

    def _show_notice(self, text: str) -> None:
        """On viser's loop: a notice shown for a few seconds."""
        self.notice_md.content = text
        self.notice_md.visible = True
        self._notice_until = time.monotonic() + 6.0

    def _toggle_recording(self) -> None:
        assert self.recording is not None
        if self.recording.recording:
            self.recording.stop()
            self._refresh_sessions()
        else:
            self.recording.start(str(self.record_label.value))

    def _chosen_session(self) -> str:
        chosen = self._session_labels.get(str(self.session_dropdown.value))
        if chosen is None:
            raise ValueError("choose a session first (record one, or Refresh list)")
        return chosen

    def _start_replay(self) -> None:
        assert self.player is not None
        self.player.start(self._chosen_session())
        hold_still_for_replay(self.loop)

    def _refresh_sessions(self) -> None:
        self.viser.run(self._show_session_list, self._list_sessions())

    def _list_sessions(self) -> dict[str, str]:
        """The dropdown's sessions: the readable ones, newest first, as "id · duration ·
        strategy" -> id (reads the sessions directory)."""
        assert self.player is not None
        self._sessions_listed_at = time.monotonic()
        recording = self.recording.active_paths() if self.recording else set()
        labels: dict[str, str] = {}
        for entry in self.player.catalogue.list():
            if entry["status"] != "ok" or \
                    any(p.name == entry["file"] for p in recording):
                continue
            duration = entry["duration_s"] or 0.0
            labels[f"{entry['id']} · {duration:.1f} s · {entry['strategy']}"] = entry["id"]
        return labels

    def _show_session_list(self, labels: dict[str, str]) -> None:
        """On viser's loop: the dropdown lists `labels`, keeping the chosen session."""
        if labels == self._session_labels:
            return
        current = self._session_labels.get(str(self.session_dropdown.value))
        self._session_labels = labels
        self.session_dropdown.options = tuple(labels) or (NO_SESSIONS,)
        keep = next((label for label, sid in labels.items() if sid == current), None)
        if keep is not None:
            self.session_dropdown.value = keep

    def _toggle_play(self) -> None:
        assert self.player is not None
        if self.player.state()["playing"]:
            self.player.pause()
        else:
            self.player.play()

    def _speed_changed(self, event: viser.GuiEvent) -> None:
        if event.client is None or self.player is None or not self.player.active:
            return
        self._speed_touched_at = time.monotonic()
        speed = float(str(self.replay_speed.value).rstrip("x"))
        self._session_action(lambda: self.player.set_speed(speed))  # type: ignore[union-attr]

    def _timeline_changed(self, event: viser.GuiEvent) -> None:
        if event.client is None or self.player is None or not self.player.active:
            return
        self._timeline_touched_at = time.monotonic()
        position = float(self.replay_time.value)
        self._session_action(lambda: self.player.seek(position))  # type: ignore[union-attr]

    def _resimulate(self) -> None:
        """Re-run with the panel's inputs; only values changed from the recorded ones
        are held (a recorded change of an untouched value still applies)."""
        assert self.player is not None
        if not self.player.active:
            self._start_replay()
        recorded = (self.player.state()["recorded"] or {}).get("params") or {}
        changes = {key: float(handle.value) for key, handle in self.resim_inputs.items()
                   if not math.isclose(float(handle.value), float(recorded.get(key, math.nan)),
                                       rel_tol=0.0, abs_tol=1e-9)}
        strategy = str(self.resim_strategy.value)
        self._resim_busy = True
        self.viser.run(self._show_resim_busy, True)
        try:
            self.player.resimulate(None if strategy == AS_RECORDED else strategy,
                                   [f"{key}={value!r}" for key, value in changes.items()])
        finally:
            self._resim_busy = False
            self.viser.run(self._show_resim_busy, False)

    def _show_resim_busy(self, busy: bool) -> None:
        self.resim_button.disabled = busy
        if busy:
            self.resim_md.content = "re-simulating…"

    def _read_sessions(self) -> _SessionsView | None:
        """The recording's and the player's state, and the session list when it is due
        (may wait on the player's lock and read the sessions directory)."""
        if self.recording is None or self.player is None:
            return None
        recording = self.recording.state()
        due = time.monotonic() - self._sessions_listed_at > SESSION_LIST_PERIOD_S
        labels = self._list_sessions() if due else None
        return _SessionsView(recording, self.player.state(), labels)

    def _show_sessions(self, view: _SessionsView) -> None:
        """On viser's loop: recording and replay controls from `view`."""
        rec = view.recording
        if rec["recording"]:
            self.record_button.label = "Stop recording"
            self.record_md.content = (
                f"● Recording **{rec['file']}** · {rec['elapsed_s']:.1f} s · "
                f"{rec['samples']} samples" + (f" · {rec['dropped']} dropped"
                                               if rec["dropped"] else "")
                + (f"  \n**Error:** {rec['error']}" if rec["error"] else ""))
        else:
            self.record_button.label = "Start recording"
            last = rec["last"]
            self.record_md.content = "not recording" if last is None else (
                f"last: **{last['file']}** · {last['duration_s']:.1f} s · "
                f"{last['samples']} samples"
                + (f"  \n**Error:** {last['error']}" if last["error"] else ""))
        if view.labels is not None:
            self._show_session_list(view.labels)

        state = view.player
        active = state["active"]
        for handle in (self.replay_play, self.replay_speed, self.replay_time,
                       self.replay_leave):
            handle.visible = active
        # A replay whose file went bad ended by itself: the panel says why.
        self.replay_md.visible = active or state["error"] is not None
        if not active and state["error"] is not None:
            self.replay_md.content = f"**Replay stopped:** {state['error']}"
        for handle in self._motion_controls:
            handle.disabled = active
        for handle in self._motion_groups:
            handle.visible = not active
        if active:
            self.replay_play.label = "Pause replay" if state["playing"] else "Play replay"
            position, duration = state["position_s"], state["duration_s"]
            self.replay_md.content = (
                f"**REPLAY** of **{state['session']}**  \n{position:.2f} / {duration:.2f} s"
                f" · {speed_label(state['speed'])} · "
                f"{'playing' if state['playing'] else 'paused'}")
            slider_max = max(math.ceil(duration * 100.0) / 100.0, 0.01)  # its label: 2 digits
            if self.replay_time.max != slider_max:
                self.replay_time.max = slider_max
            if time.monotonic() - self._timeline_touched_at > OPERATOR_HOLD_S:
                self.replay_time.value = round(min(position, slider_max), 2)
            if time.monotonic() - self._speed_touched_at > OPERATOR_HOLD_S:
                self.replay_speed.value = speed_label(state["speed"])
            if self._resim_filled_for != state["session"]:
                self._resim_filled_for = state["session"]
                recorded = (state["recorded"] or {}).get("params") or {}
                for key, handle in self.resim_inputs.items():
                    if isinstance(recorded.get(key), int | float):
                        handle.value = float(recorded[key])
        self.resim_button.disabled = self._resim_busy
        if not self._resim_busy:
            self.resim_md.content = resim_text(state["resim"])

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
                self.viser.run(self._show_notice, f"**Rejected:** {exc}")
        future.add_done_callback(done)
        return future

    def _read_panel(self, sample: Sample | None) -> _PanelView:
        """What the panel shows now, with `sample` the newest live one."""
        status = self.loop.status
        sessions = self._read_sessions()
        text = None
        if sessions is not None and sessions.player["active"]:
            text = self._replay_status_text(sessions.player, status)
        elif sample is not None:
            text = self._status_text(sample, status)
        return _PanelView(status, text, sessions)

    def _show_panel(self, view: _PanelView) -> None:
        """On viser's loop: the panel from `view`; an input the operator touched in the
        last OPERATOR_HOLD_S, or whose change is on its way, is left alone."""
        status = view.status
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
        self.estop_reset_button.disabled = not status.estop and not status.tripped
        self.pause_button.label = "Resume" if status.paused else "Pause"
        if self.notice_md.visible and time.monotonic() > self._notice_until:
            self.notice_md.visible = False
        if view.sessions is not None:
            self._show_sessions(view.sessions)
        if view.status_text is not None:
            self.status_md.content = view.status_text

    def _replay_status_text(self, replay: dict[str, Any], status: LoopStatus) -> str:
        lines = []
        if status.estop:
            lines.append("**EMERGENCY STOP LATCHED** (live twin)")
        lines.append(f"**REPLAY** of session **{replay['session']}**: the scene shows the "
                     "recording, the live twin keeps running unseen; motion controls are off")
        if self.player is not None:
            current = self.player.current()
            if current is not None:
                sample = current["sample"]
                params = current["params"]
                lines.append(f"recorded strategy **{sample['strategy']}** · module "
                             f"**{sample['module']}** · |tau| "
                             f"**{sample['force_mN']['norm']:.0f} mN** (beta "
                             f"{params.get('beta_mN', 0):g})")
        lines.append(f"session time {replay['position_s']:.2f} / {replay['duration_s']:.2f} s")
        return "  \n".join(lines)

    def _status_text(self, sample: Sample, status: LoopStatus) -> str:
        stats = self.loop.stats()
        lines = []
        if status.estop:
            lines.append("**EMERGENCY STOP LATCHED**: zero joint velocity, no learning")
            latched = self.loop.safety_state.get("plant", {}).get("robot_stop_latched")
            if latched is not None:  # a robot: does its own stop latch say so too?
                lines.append("the robot's own stop latch: **acknowledged**" if latched
                             else "the robot's own stop latch: **not acknowledged yet**")
        if status.tripped:
            lines.append(f"**SAFETY TRIP: {', '.join(status.tripped)}**: motion held until "
                         "Reset")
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
        """One frame: poses from the newest samples (the replay's while one is on; the
        live samples are then drained and left unseen); the panel every third frame.
        Read here (the replay's frame may read its file), shown on viser's loop."""
        samples = self.buffer.drain()
        shown = self.player.frame() if self.player is not None else None
        latest = self.loop.latest
        panel = self._read_panel(samples[-1] if samples else latest) \
            if self._frames % 3 == 0 else None
        self._frames += 1
        self.viser.run(self._show_frame, samples, shown, latest, panel)

    def _show_frame(self, samples: list[Sample], shown: PlayerFrame | None,
                    latest: Sample | None, panel: _PanelView | None) -> None:
        if shown is not None:
            self._show_replay(shown)
        elif samples:
            self._show_live(samples)
        elif self.displayed_replay is not None and latest is not None:
            self._show_live([latest])  # left a replay while the loop is paused
        if panel is not None:
            self._show_panel(panel)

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
