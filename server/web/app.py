"""The console's web application: one origin for the page, the API and the 3D scene.

`Console` assembles the running parts: the control loop in a process of its own
(`LoopProcess`), a viser server on an internal 127.0.0.1 port with the scene and panel
(`ConsoleScene`), the stream hub, the recording and the player. `create_app(console)`
is the FastAPI app in front of them: `/` the page, `/viser/...` viser through the
proxy, `/api/...` the loop's routes, the sessions catalogue and recording and replay,
`/compare` the comparison of two runs, all behind `RequestGuard` and the operator
token. The routes, the access rules and the data flow: docs/architecture.md and the
README's API section.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import io
import logging
import secrets
from collections.abc import AsyncIterator, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import viser
from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    Request,
    WebSocket,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.concurrency import run_in_threadpool
from starlette.routing import Match

from controller.kinematics import HpsmKinematics
from controller.plant import PlantFactory
from controller.scenario import Scenario, build_scenario
from server.runtime.cpus import allowed_cpus, pin_process
from server.runtime.loop import LoopSpec, console_state
from server.runtime.loop_process import LoopProcess
from server.runtime.presets import Preset, paper_presets
from server.web.auth import (
    OPEN_ACCESS,
    OperatorAccess,
    client_address,
    document_operator_security,
    operator_router,
    require_operator_for_changes,
)
from server.web.close_codes import CLOSE_TRY_AGAIN_LATER
from server.web.compare_api import make_compare_router
from server.web.event_log import EventLog
from server.web.guard import GuardPolicy, RequestGuard, allowed_host_names, document_request_guard
from server.web.live_api import make_console_router
from server.web.loop_api import api_router, document_presets
from server.web.responses import document_errors, validation_detail
from server.web.scene import ConsoleScene
from server.web.scene_demand import SceneDemand
from server.web.sessions_api import make_router as make_sessions_router
from server.web.sessions_panel import hold_still_for_replay
from server.web.slots import ConnectionSlots
from server.web.stream import (
    ReplayTick,
    StreamFeed,
    StreamHub,
    cancel_task,
    encode_json,
)
from server.web.viser_gate import answering_only
from server.web.viser_proxy import ViserHttpProxy, proxy_viser_socket
from sessions.catalogue import default_sessions_dir
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer

log = logging.getLogger(__name__)


def web_assets_dir() -> Path:
    return Path(str(resources.files("web_assets")))


def live_scenario(scenario: Scenario, period_s: float) -> Scenario:
    """The scenario the live twin runs: the loop's period as its step and no scripted
    eye rotations (the "signal-set" preset plays them). Built from the raw TOML dict, so
    that `scenario.raw`, which a recording's metadata holds, rebuilds exactly this twin
    (and a re-simulation of a console session runs at the console's step)."""
    raw = copy.deepcopy(scenario.raw)
    raw.setdefault("run", {})["step_s"] = float(period_s)
    raw["events"] = []
    return build_scenario(raw)


# Waking from a sleep on this project's machines takes 56 us at the median and over a
# millisecond at p99.9 (server.runtime.loop ControlLoop); spinning the last millisecond
# holds a 1 kHz loop to its period.
DEFAULT_SPIN_S = 0.001


# Websocket clients at once: the page's stream and scene, per browser tab (server.web.slots).
MAX_STREAM_CLIENTS = 64


MAX_VISER_CLIENTS = 32


class Console:
    """The running console: loop, viser scene and stream hub, started and stopped together.

    scenario: the twin's scenario; its step becomes `period_s` (the loop runs the twin in
    real time) and its scripted eye rotations are left to the "signal-set" preset, so the
    live twin starts idle. presets: master presets (default: `paper_presets(scenario)`).
    sessions_dir: where recordings go and replays come from (default:
    `sessions.catalogue.default_sessions_dir()`, i.e. $RCM_SESSIONS_DIR or
    ~/.local/share/rcm-console/sessions); created at the first recording.
    robot: drive this plant instead of the twin (a robot over the network:
    `server.robot.network_plant.RobotLink`); the scenario then gives the robot model,
    the parameters and the safety limits.
    spin_s: the loop waits actively for the last spin_s of each period (`ControlLoop`);
    the default, DEFAULT_SPIN_S, is all of a 1 kHz period and a tenth of the 10 ms one.
    loop_cpu: give the loop's process this CPU alone: it runs there only and this
    process (with whatever it starts later) on the others (see
    `server.runtime.loop_process.dedicated_cpu`); None leaves both to the scheduler.
    """

    def __init__(self, scenario: Scenario, period_s: float = 0.01,
                 presets: dict[str, Preset] | None = None, scene_rate_hz: float = 30.0,
                 stream_rate_hz: float = 50.0,
                 sessions_dir: str | Path | None = None,
                 access: OperatorAccess = OPEN_ACCESS, robot: PlantFactory | None = None,
                 spin_s: float = DEFAULT_SPIN_S, loop_cpu: int | None = None) -> None:
        if not 0.001 <= period_s <= 1.0:
            raise ValueError(f"loop period must be in [0.001, 1] s, got {period_s}")
        self.scenario = scenario
        self.access = access
        spec = LoopSpec(live_scenario(scenario, period_s),
                        paper_presets(scenario) if presets is None else presets, robot,
                        spin_s)
        self.live_scenario = spec.scenario
        self.robot = HpsmKinematics(Path(scenario.urdf) if scenario.urdf else None)
        # The loop runs in a child process of its own (server.runtime.loop_process), so that
        # the web server, the scene and the recorder cannot delay it.
        self.loop = LoopProcess(spec, loop_cpu)
        self.sessions_dir = Path(sessions_dir).expanduser() if sessions_dir is not None \
            else default_sessions_dir()
        self.recording = LiveRecording(self.loop, self.sessions_dir)
        # The page's event log: the loop's events, its module changes, the recordings.
        self.events = EventLog()
        self.loop.add_event_listener(self.events.event)
        self.loop.add_sink(self.events)
        self.recording.listeners.append(self.events.recording)
        self.player = ConsolePlayer(self.sessions_dir, is_recording=self._is_recording)
        self.hub = StreamHub(StreamFeed(self.loop, self.loop.subscribe("stream", maxlen=64),
                                         self.player),
                             self.encode_message, stream_rate_hz)
        self.loop.add_status_listener(self.hub.nudge)
        self.scene_demand = SceneDemand()  # the pages' 3D view modes, from their streams
        self.stream_slots = ConnectionSlots(MAX_STREAM_CLIENTS, "state stream")
        self.viser_slots = ConnectionSlots(MAX_VISER_CLIENTS, "3D scene")
        self.scene_rate_hz = scene_rate_hz
        self.viser_server: viser.ViserServer | None = None
        # What the proxy shows viser's internal port; nothing else gets in
        # (server.web.viser_gate).
        self.viser_secret = secrets.token_urlsafe(32)
        self.scene: ConsoleScene | None = None

    @property
    def viser_port(self) -> int:
        if self.viser_server is None:
            raise RuntimeError("the console is not started")
        return int(self.viser_server.get_port())

    def _is_recording(self, path: Path) -> bool:
        return path.resolve() in {p.resolve() for p in self.recording.active_paths()}

    def recording_summary(self) -> dict[str, Any]:
        """The few recording figures every stream message carries."""
        state = self.recording.state()
        return {"recording": state["recording"], "file": state["file"],
                "elapsed_s": state["elapsed_s"], "error": state["error"]}

    def encode_state(self, sample: Any) -> str:
        return encode_json(self.loop.state_dict(sample))

    def encode_message(self, item: Any) -> str:
        """A stream message: the live state of `item` (a loop sample), or for a replay
        tick, the replayed state (`console_state` of the replayed sample)."""
        replayed = self.player.current() if isinstance(item, ReplayTick) else None
        if replayed is None:
            sample = None if isinstance(item, ReplayTick) else item
            state = self.loop.state_dict(sample)
            if state is None:
                return encode_json({"replay": None, "recording": self.recording_summary()})
            return encode_json({**state, "replay": None, "events_seq": self.events.seq,
                                "recording": self.recording_summary()})
        latest = self.loop.latest
        return encode_json({
            **console_state(replayed["sample"], self.loop.status, self.loop.stats(),
                            self.loop.safety_state, replayed_params=replayed["params"]),
            "replay": {**replayed["replay"], "rerun_force_mN": replayed["rerun_force_mN"]},
            "live": None if latest is None else {"step": latest.step, "t_s": latest.t_s},
            "recording": self.recording_summary()})

    def hold_still_for_replay(self) -> None:
        hold_still_for_replay(self.loop)

    def start(self) -> None:
        """Start the control loop, viser (internal port) and the scene updater."""
        if self.loop.cpu is not None and (others := allowed_cpus() - {self.loop.cpu}):
            pin_process(others)
        self.loop.start()  # first: the scene's panel shows the loop's status
        # viser prints its own (internal) URL; the user must see only the console's.
        with contextlib.redirect_stdout(io.StringIO()), answering_only(self.viser_secret):
            self.viser_server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.scene = ConsoleScene(self.viser_server, self.loop, self.robot,
                                  self.live_scenario.plant.eye, self.scene_rate_hz,
                                  recording=self.recording, player=self.player,
                                  access=self.access, demand=self.scene_demand)
        self.scene.start()

    def stop(self) -> None:
        # A recording in progress is closed (indexed) while the loop still runs.
        self.recording.close()
        self.player.close()
        if self.scene is not None:
            self.scene.stop()
        self.loop.stop()
        if self.viser_server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.viser_server.stop()
            self.viser_server = None

    def viser_clients(self) -> int:
        return 0 if self.viser_server is None else len(self.viser_server.get_clients())

    def scene_pose_rate_hz(self) -> float:
        """How often the 3D scene's poses are sent now (Hz; `ConsoleScene.pose_rate_hz`)."""
        return self.scene_rate_hz if self.scene is None else self.scene.pose_rate_hz()


def create_app(console: Console, extra_routers: Sequence[APIRouter] = (),
               guard: GuardPolicy | None = None) -> FastAPI:
    """The FastAPI app serving `console` (which the caller starts and stops).

    guard: the host names it answers to and the body limit (server.web.guard);
    default: the loopback names and MAX_BODY_BYTES.
    """

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub_task = asyncio.create_task(console.hub.run())
        try:
            yield
        finally:
            await cancel_task(hub_task)

    # FastAPIOffline: /docs and /redoc from the installed package, not a CDN (consoles
    # often run on lab networks without internet access).
    app = FastAPIOffline(
        title="rcm-console",
        description="Operator console and digital twin for online RCM adjustment "
                    "(Xia et al.). Units: mm, mN, rad, s; frames: base (z up) unless "
                    "'abc' (force sensor).",
        version="0.1.0", lifespan=lifespan,
        # One gate for every route, including routers mounted below and later: with an
        # operator token, a change without it gets 401 (server.web.auth).
        dependencies=[Depends(require_operator_for_changes)])
    app.state.console = console
    app.state.operator_access = console.access
    # Before any route: the Host, the change header and Origin, the body's size.
    app.add_middleware(RequestGuard, policy=guard or GuardPolicy(allowed_host_names()),
                       serves=lambda scope: any(route.matches(scope)[0] is Match.FULL
                                                for route in app.router.routes))
    document_operator_security(app)
    document_request_guard(app)
    document_errors(app)
    document_presets(app, tuple(console.loop.presets))

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": validation_detail(exc)})
    app.include_router(api_router(console))
    app.include_router(operator_router())
    app.include_router(make_sessions_router(console.sessions_dir,
                                            active_paths=console.recording.active_paths,
                                            worker=console.player.worker,
                                            replaying=lambda: console.player.session_id))
    app.include_router(make_console_router(console.recording, console.player,
                                           on_replay_start=console.hold_still_for_replay))
    app.include_router(make_compare_router(console.sessions_dir, console.player,
                                           console.recording.active_paths))
    for router in extra_routers:
        app.include_router(router)

    assets = web_assets_dir()
    app.mount("/static", StaticFiles(directory=assets), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(assets / "index.html", media_type="text/html")

    @app.get("/compare", include_in_schema=False)
    def compare_page() -> FileResponse:
        return FileResponse(assets / "compare.html", media_type="text/html")

    viser_http = ViserHttpProxy(lambda: console.viser_port, console.viser_secret)

    @app.get("/viser", include_in_schema=False)
    def viser_root() -> RedirectResponse:
        return RedirectResponse("/viser/")

    @app.get("/viser/{path:path}", include_in_schema=False)
    async def viser_asset(path: str, request: Request) -> Response:
        gzip_ok = "gzip" in request.headers.get("accept-encoding", "")
        status, body, headers = await run_in_threadpool(viser_http.fetch, path, gzip_ok)
        return Response(body, status_code=status, headers=headers)

    @app.websocket("/viser")
    async def viser_socket(websocket: WebSocket) -> None:
        with console.viser_slots.held(client_address(websocket)) as free:
            if not free:  # accepted as viser's client asks, so that it sees the 1013
                offered = list(websocket.scope.get("subprotocols", []))
                await websocket.accept(subprotocol=offered[0] if offered else None)
                await websocket.close(CLOSE_TRY_AGAIN_LATER, console.viser_slots.refusal())
                return
            await proxy_viser_socket(websocket, console.viser_port, console.viser_secret)

    return app
