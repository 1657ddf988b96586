"""The viser digital twin and control panel, kept up to date from the loop's samples.

`ConsoleScene` puts the twin (`TwinView`) and the panel (`ConsolePanel`) on one viser
server and runs the updater thread at `rate_hz` (30-60 Hz; viser batches messages per
1/60 s), apart from the control loop. Each frame it reads what to show on its own
thread (a replay's frame may read its file) and shows it on viser's event loop.

While the player has a session on, the twin shows the replayed samples (the recorded
beta and c colour the arrow), the status says REPLAY and of which session, and the
motion controls are disabled; the live loop keeps running unseen.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

import viser

from controller.kinematics import HpsmKinematics
from controller.sample_buffer import SampleBuffer
from controller.simulation import Sample
from controller.twin.eye import EyeParams
from server.runtime.loop_process import LoopProcess
from server.web.auth import OPEN_ACCESS, OperatorAccess
from server.web.panel import ConsolePanel, PanelView
from server.web.scene_demand import OFF_POSE_RATE_HZ, SceneDemand
from server.web.twin_view import TwinView
from server.web.viser_loop import ViserLoop
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer, PlayerFrame

log = logging.getLogger(__name__)

# The newest samples the scene's buffer keeps between two frames.
HELD_SAMPLES = 64


class ConsoleScene:
    """The twin and the panel on `server`, updated from `loop` by a thread of its own."""

    def __init__(self, server: viser.ViserServer, loop: LoopProcess, robot: HpsmKinematics,
                 eye: EyeParams, rate_hz: float = 30.0,
                 recording: LiveRecording | None = None,
                 player: ConsolePlayer | None = None,
                 access: OperatorAccess = OPEN_ACCESS,
                 demand: SceneDemand | None = None) -> None:
        if not 1.0 <= rate_hz <= 120.0:
            raise ValueError(f"scene rate must be in [1, 120] Hz, got {rate_hz}")
        self.viser = ViserLoop(server)
        self.loop = loop
        self.rate_hz = rate_hz
        self.player = player
        self.demand = demand
        self.server = server
        self.buffer: SampleBuffer[Sample] = loop.subscribe("scene", maxlen=HELD_SAMPLES)
        # Drained, not yet shown: the samples between two poses at the slowest pose rate.
        self._held: deque[Sample] = deque(maxlen=max(
            HELD_SAMPLES, math.ceil(1.0 / (OFF_POSE_RATE_HZ * loop.period_s))))
        self._frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.view = TwinView(server, robot, eye)
        self.panel = ConsolePanel(server, self.viser, loop, recording, player, access,
                                  self.view.camera_views)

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

    def pose_rate_hz(self) -> float:
        """How often the twin is posed: rate_hz, or less while no page draws the scene
        live (`SceneDemand.pose_rate_hz`)."""
        if self.demand is None:
            return self.rate_hz
        return self.demand.pose_rate_hz(self.rate_hz, len(self.server.get_clients()))

    def pose_every(self) -> int:
        """Pose the twin on every how many frames (1 at rate_hz)."""
        return max(1, round(self.rate_hz / self.pose_rate_hz()))

    def update(self) -> None:
        """One frame: poses from the newest samples (the replay's while one is on; the
        live samples are then drained and left unseen) on every `pose_every()` frames;
        the panel every third frame. Read here (the replay's frame may read its file),
        shown on viser's loop."""
        self._held.extend(self.buffer.drain())
        poses = self._frames % self.pose_every() == 0
        samples = list(self._held) if poses else []
        if poses:
            self._held.clear()
        shown = self.player.frame() if self.player is not None and poses else None
        latest = self.loop.latest
        panel = self.panel.read(latest) if self._frames % 3 == 0 else None
        self._frames += 1
        if poses or panel is not None:
            self.viser.run(self._show_frame, poses, samples, shown, latest, panel)

    def _show_frame(self, poses: bool, samples: list[Sample], shown: PlayerFrame | None,
                    latest: Sample | None, panel: PanelView | None) -> None:
        if poses:
            self._show_poses(samples, shown, latest)
        if panel is not None:
            self.panel.show(panel)

    def _show_poses(self, samples: list[Sample], shown: PlayerFrame | None,
                    latest: Sample | None) -> None:
        params = self.loop.status.params
        if shown is not None:
            self.view.show_replay(shown)
        elif samples:
            self.view.show_live(samples, params.beta_mN, params.c_mN)
        elif self.view.displayed_replay is not None and latest is not None:
            # left a replay while the loop is paused
            self.view.show_live([latest], params.beta_mN, params.c_mN)
        else:
            self.view.settle()  # nothing moved: the decor a draw left for later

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
