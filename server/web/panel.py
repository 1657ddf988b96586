"""The viser control panel: e-stop and status first, then where to start (the presets
and the camera views), strategy and parameters, the virtual master, the eye rotation,
run controls, the sessions folders (`SessionsPanel`) and the legend.

Every control sends its change to the loop and is re-synchronised from the loop's
state, so a change made through the API shows here and a refused change springs back.
With an operator token, every control but the e-stop is locked in each browser until
the token is entered there (`PanelAccess`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import viser

from controller.params import HUMAN_CAUSED_MODES, PARAMS, STRATEGIES
from controller.requests import (
    MASTER_MAX_INSERTION_MM_S,
    PAPER_EYE_ANGLE_RAD,
    EStop,
    EStopReset,
    Pause,
    PlayPreset,
    Request,
    Reset,
    ResetLearning,
    Resume,
    RotateEye,
    SetMaster,
    SetParams,
    request_bounds,
)
from controller.simulation import Sample
from server.runtime.loop import LoopStatus
from server.runtime.loop_process import LoopProcess
from server.web.auth import OPEN_ACCESS, OperatorAccess
from server.web.camera_views import CameraView, point_camera
from server.web.confirm_click import ConfirmClick
from server.web.panel_access import PanelAccess
from server.web.sessions_panel import OPERATOR_HOLD_S, SessionsPanel, SessionsView
from server.web.viser_loop import ViserLoop
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer
from sessions.scene import LEGEND


@dataclass(frozen=True)
class PanelView:
    """A panel refresh's inputs, read off viser's loop."""

    status: LoopStatus
    status_text: str | None
    sessions: SessionsView | None


@dataclass
class _Binding:
    """A panel input kept in step with one value of the loop's state."""

    handle: Any
    read: Callable[[LoopStatus], Any]
    pending: Future[Any] | None = field(default=None)


START_HERE = ("**Start here:** play a preset, or drive the master (arrows, W / S); "
              "*Trocar close-up* shows the markers by name.")
PRESET_LABELS = {"signal-set": "Paper signal set", "sweep": "Sweep"}

KEYBOARD = ("**Keyboard** (console page): arrows: theta1 / theta2; W / S: insert / retract; "
            "release to stop; Esc: emergency stop.")


class ConsolePanel:
    """Builds the panel on `server`'s GUI; `read` (any thread) then `show` (viser's
    loop) bring it up to date. viser calls the controls' callbacks on its threads and
    they only queue requests on the loop. camera_views: the 3D view's camera presets by
    name (`TwinView.camera_views`); a click moves that browser's camera only."""

    def __init__(self, server: viser.ViserServer, viser_loop: ViserLoop, loop: LoopProcess,
                 recording: LiveRecording | None = None,
                 player: ConsolePlayer | None = None,
                 access: OperatorAccess = OPEN_ACCESS,
                 camera_views: Callable[[], Mapping[str, CameraView]] | None = None) -> None:
        self.server = server
        self.camera_views = camera_views
        self.viser = viser_loop
        self.loop = loop
        self.recording = recording
        self.player = player
        # Panel inputs that move the live twin: disabled (or hidden, for button groups,
        # which viser cannot disable) during a replay.
        self._motion_controls: list[Any] = []
        self._motion_groups: list[Any] = []
        self._bindings: list[_Binding] = []
        # Panel inputs by controller parameter name (strategy, beta_mN, ...).
        self.param_controls: dict[str, Any] = {}
        self._notice_until = 0.0
        self._build()
        # With an operator token, every control but the e-stop (and the camera views,
        # which move no robot) is locked for viewers until they enter the token.
        open_controls = [self.estop_button]
        if self.view_group is not None:
            open_controls.append(self.view_group)
        self.panel_access = PanelAccess(server, access, open_controls=open_controls,
                                        place_after=self.estop_reset_button)

    def _build(self) -> None:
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
        self.estop_button.on_click(self._clicked(lambda: EStop(source="panel")))
        # Resets ask for a second click; the stop itself never does.
        self._confirmed(self.estop_reset_button, lambda: EStopReset(source="panel"))

        # Where to start, above the fold at 1280x800: the presets and the camera views.
        gui.add_markdown(START_HERE)
        names = sorted(self.loop.presets)
        if names:
            group = gui.add_button_group("presets", [PRESET_LABELS.get(n, n) for n in names])
            by_label = {PRESET_LABELS.get(n, n): n for n in names}
            group.on_click(lambda event: self._report(
                self.loop.request(PlayPreset(by_label[event.target.value], source="panel"))))
            self._motion_groups.append(group)  # button groups cannot be disabled
        self.view_group = None
        if self.camera_views is not None:
            self.view_group = gui.add_button_group("view", tuple(self.camera_views()))
            self.view_group.on_click(self._view_clicked)

        with gui.add_folder("Strategy and parameters"):
            strategy = gui.add_dropdown("strategy", STRATEGIES, initial_value=params.strategy)
            self._bind_param(strategy, "strategy", str)
            mode = gui.add_dropdown("human-caused module", HUMAN_CAUSED_MODES,
                                    initial_value=params.human_caused_mode)
            self._bind_param(mode, "human_caused_mode", str)
            for name, bounds in PARAMS.items():  # those with a slider, in their order
                if bounds.slider is None or bounds.step is None:
                    continue
                low, high = bounds.slider
                value = float(getattr(params, name))
                handle = gui.add_slider(bounds.label, low, max(high, value), bounds.step,
                                        value)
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
            stop.on_click(self._clicked(lambda: SetMaster(source="panel")))
            self._motion_controls.extend(self.master_sliders)

        with gui.add_folder("Eye"):
            # In rad, as the traces' angles and the event log; the paper's 10 deg.
            angle = request_bounds(RotateEye, "angle_rad")
            low, high = angle.slider
            self.eye_angle = gui.add_slider(angle.label, low, high, angle.step,
                                            PAPER_EYE_ANGLE_RAD)
            self.eye_axis = gui.add_vector3("axis (base frame)", (0.0, 1.0, 0.0), step=0.1)
            self.eye_duration = gui.add_number("duration (s)", 0.5, min=0.0, max=30.0,
                                               step=0.1)
            rotate = gui.add_button("Rotate eye")
            rotate.on_click(self._clicked(lambda: RotateEye(
                float(self.eye_angle.value),
                tuple(float(v) for v in self.eye_axis.value),
                float(self.eye_duration.value), source="panel")))
            self._motion_controls.append(rotate)

        with gui.add_folder("Run"):
            self.pause_button = gui.add_button("Pause")
            self.pause_button.on_click(self._clicked(lambda: (
                Resume if self.loop.status.paused else Pause)(source="panel")))
            reset = gui.add_button("Reset twin")
            self._confirmed(reset, lambda: Reset(source="panel"))
            self._motion_controls.append(reset)
            self._confirmed(gui.add_button("Reset learning"),
                            lambda: ResetLearning(source="panel"))

        self.sessions: SessionsPanel | None = None
        if self.recording is not None and self.player is not None:
            self.sessions = SessionsPanel(gui, self.viser, self.loop, self.recording,
                                          self.player, self._motion_controls,
                                          self._motion_groups, self._show_notice,
                                          self.server)

        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_markdown(LEGEND + "\n\n" + KEYBOARD)

    def _view_clicked(self, event: viser.GuiEvent) -> None:
        """A camera view for the browser that asked (viser's thread pool)."""
        if event.client is None or self.camera_views is None:
            return
        view = self.camera_views()[str(event.target.value)]
        self.viser.run(point_camera, event.client.camera, view)

    def _confirmed(self, button: Any, request: Callable[[], Request]) -> None:
        """`button` sends `request` on a confirmed click (`ConfirmClick`)."""
        ConfirmClick(self.server, button, self.viser,
                     lambda: self._report(self.loop.request(request())))

    def _show_notice(self, text: str) -> None:
        """On viser's loop: a notice shown for a few seconds."""
        self.notice_md.content = text
        self.notice_md.visible = True
        self._notice_until = time.monotonic() + 6.0

    def _bind_param(self, handle: Any, name: str, kind: type) -> None:
        binding = _Binding(handle, lambda s: getattr(s.params, name))
        self._bindings.append(binding)
        self.param_controls[name] = handle

        def changed(event: viser.GuiEvent) -> None:
            if event.client is None:  # our own re-synchronisation, not the operator
                return
            binding.pending = self._report(
                self.loop.request(SetParams({name: kind(handle.value)}, source="panel")))

        handle.on_update(changed)

    def _master_changed(self, binding: _Binding) -> Callable[[viser.GuiEvent], None]:
        def changed(event: viser.GuiEvent) -> None:
            if event.client is None:
                return
            theta1, theta2, insertion = (float(h.value) for h in self.master_sliders)
            insertion = max(-MASTER_MAX_INSERTION_MM_S, min(MASTER_MAX_INSERTION_MM_S,
                                                            insertion))
            binding.pending = self._report(
                self.loop.request(SetMaster(theta1, theta2, insertion, source="panel")))
        return changed

    def _clicked(self, request: Callable[[], Request]) -> Callable[[Any], None]:
        """A button's handler: send the request it makes, show a refusal."""
        def on_click(event: Any) -> None:
            self._report(self.loop.request(request()))
        return on_click

    def _report(self, future: Future[Any]) -> Future[Any]:
        """Show a rejected request in the panel for a few seconds."""
        def done(f: Future[Any]) -> None:
            exc = f.exception()
            if exc is not None:
                # The loop process's reply thread calls this: it must not wait on viser.
                self.viser.post(self._show_notice, f"**Rejected:** {exc}")
        future.add_done_callback(done)
        return future

    def read(self, sample: Sample | None) -> PanelView:
        """What the panel shows now, with `sample` the newest live one."""
        status = self.loop.status
        sessions = None if self.sessions is None else self.sessions.read()
        text = None
        if sessions is not None and sessions.player["active"]:
            text = self._replay_status_text(sessions.player, status)
        elif sample is not None:
            text = self._status_text(sample, status)
        return PanelView(status, text, sessions)

    def show(self, view: PanelView) -> None:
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
        if view.sessions is not None and self.sessions is not None:
            self.sessions.show(view.sessions)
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
        lines.append(f"twin time {replay['t_s']:.2f} / {replay['end_t_s']:.2f} s")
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
