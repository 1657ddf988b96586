"""The console's web application: one origin for the page, the API and the 3D scene.

`Console` assembles the running parts: the control loop on the twin (server/loop.py),
in a child process of its own (server/loop_process.py); a viser server on an internal
127.0.0.1 port with the scene and panel (server/scene.py); and the websocket stream
hub (server/stream.py).
`create_app(console)` is the FastAPI app in front of them:

- `/` the console page (web_assets/), which embeds the viser client from `/viser/`;
- `/viser/...` viser's own page and assets, proxied from its internal port, and
  `WS /viser`, its websocket, proxied the same way. viser's client opens its socket
  at its page's own URL with `http` replaced by `ws` and the trailing slash dropped
  (viser/client/src/App.tsx, `getDefaultServerFromUrl`), so the page at `/viser/`
  connects to `ws://HOST:PORT/viser`, whether it is opened directly or in an iframe.
  viser's internal port answers this proxy only (server/viser_gate.py: a header with a
  secret of this console's), and the proxy asks it for plain paths only;
- `/api/...` the operator API (OpenAPI at `/docs`), and `WS /api/stream`;
- `/api/sessions...` the sessions catalogue (sessions/api.py) and `/api/recording...`,
  `/api/replay...` recording and replay in the console (sessions/console_api.py).

Recording and replay: `Console` holds one `sessions.live.LiveRecording` of its loop
and one `sessions.player.ConsolePlayer`. While a replay is on, the loop keeps running
but the scene (server/scene.py) and the stream show the replay: `WS /api/stream` then
sends the replayed sample (with the recorded parameters and a `replay` block) instead
of the live one, at the same rate; the live e-stop, pause and loop figures stay in every
message. Motion requests (master, presets, eye rotation, reset) are refused with 409
during a replay, and starting one stops the virtual master, so that the live twin
holds still while nobody watches it.

Access: in front of every route, `RequestGuard` (server/web_guard.py) takes changes
and websockets from the console's own page only (the header X-RCM-Request: 1, Origin,
Host) and bounds bodies; one app-wide dependency (server/auth.py) gives 401 to any
change without the operator token when the console has one; reads, the stream and the
emergency stop stay open; the panel locks its controls per browser and the websocket
routes check what browsers send.

Seams for later work: `create_app(extra_routers=...)` mounts further routers beside the
console's (the access dependency covers them too); the loop's sinks and event listeners
take the recorder (server/loop.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import io
import json
import logging
import math
import secrets
import urllib.error
import urllib.request
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from concurrent.futures import Future
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import viser
import websockets
import websockets.asyncio.client
from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    HTTPException,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from pydantic import Field, model_validator
from starlette.concurrency import run_in_threadpool
from starlette.routing import Match

from controller.kinematics import HpsmKinematics
from controller.params import AIRS_VARIANTS, STRATEGIES
from controller.scenario import Scenario, build_scenario
from server.auth import (
    OPEN_ACCESS,
    VISER_CLIENT_BYTES_PER_S,
    ByteBudget,
    OperatorAccess,
    document_operator_security,
    operator_router,
    require_operator_for_changes,
    stream_message_refusal,
    viser_message_refusal,
)
from server.bodies import Number, RequestBody
from server.loop import (
    MASTER_MAX_INSERTION_MM_S,
    MASTER_MAX_THETA_RAD_S,
    CommandRejectedError,
    LoopSpec,
    Preset,
    command_dict,
    paper_presets,
)
from server.loop_process import LoopProcess, allowed_cpus, pin_process
from server.scene import ConsoleScene, hold_still_for_replay
from server.slots import CLOSE_TRY_AGAIN_LATER, ConnectionSlots
from server.stream import SampleBuffer, StreamHub, cancel_task
from server.viser_gate import PROXY_HEADER, answering_only, asset_path
from server.web_guard import (
    GuardPolicy,
    RequestGuard,
    allowed_host_names,
    document_request_guard,
)
from sessions.api import make_router as make_sessions_router
from sessions.catalogue import default_sessions_dir
from sessions.console_api import make_console_router
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer
from sessions.responses import amend_openapi, document_errors, errors

log = logging.getLogger(__name__)

# How long an API request waits for the loop to apply its change.
APPLY_TIMEOUT_S = 3.0


def web_assets_dir() -> Path:
    return Path(str(resources.files("web_assets")))


def json_safe(value: Any) -> Any:
    """A copy with non-finite floats replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def encode_json(value: Any) -> str:
    try:
        return json.dumps(value, allow_nan=False)
    except ValueError:
        return json.dumps(json_safe(value), allow_nan=False)


def live_scenario(scenario: Scenario, period_s: float) -> Scenario:
    """The scenario the live twin runs: the loop's period as its step and no scripted
    eye rotations (the "signal-set" preset plays them). Built from the raw TOML dict, so
    that `scenario.raw`, which a recording's metadata holds, rebuilds exactly this twin
    (and a re-simulation of a console session runs at the console's step)."""
    raw = copy.deepcopy(scenario.raw)
    raw.setdefault("run", {})["step_s"] = float(period_s)
    raw["events"] = []
    return build_scenario(raw)


class _ReplayTick:
    """Stands, in the stream hub's queue, for "send the replay's current frame"."""


_REPLAY_TICK = _ReplayTick()


class _StreamFeed:
    """What `WS /api/stream` sends, drained by the hub as it drains a SampleBuffer: the
    loop's samples, or while a replay is on, a replay tick whenever the loop stepped or
    the replay moved (so a replay streams at the live rate, and also while the live
    loop is paused). When the loop's process has died, its last sample once more, so
    that every page learns it (`loop.process.alive` is then false)."""

    def __init__(self, loop: LoopProcess, live: SampleBuffer[Any],
                 player: ConsolePlayer) -> None:
        self.loop = loop
        self.live = live
        self.player = player
        self._last_view: tuple[Any, ...] | None = None
        self._death_told = False

    def drain(self) -> list[Any]:
        live = self.live.drain()
        if not live and not self._death_told and self.loop.died:
            self._death_told = True
            live = [self.loop.latest] if self.loop.latest is not None else []
        view = self.player.view_key()
        if view is None:
            self._last_view = None
            return live
        if live or view != self._last_view:
            self._last_view = view
            return [_REPLAY_TICK]
        return []


# Waking from a sleep on this project's machines takes 56 us at the median and over a
# millisecond at p99.9 (server/loop.py ControlLoop); spinning the last millisecond
# holds a 1 kHz loop to its period.
DEFAULT_SPIN_S = 0.001
# Websocket clients at once: the page's stream and scene, per browser tab (server.slots).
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
    robot_url: drive the robot at this udp:// or tcp:// address (server/network_plant.py)
    instead of the twin; the scenario then gives the robot model, the parameters and the
    safety limits. robot_key: the link's pre-shared key (server/robot_key.py); without
    one, insecure_robot_link must say that the unauthenticated version 1 is wanted.
    spin_s: the loop waits actively for the last spin_s of each period (`ControlLoop`);
    the default, DEFAULT_SPIN_S, is all of a 1 kHz period and a tenth of the 10 ms one.
    loop_cpu: give the loop's process this CPU alone: it runs there only and this
    process (with whatever it starts later) on the others (see
    `server.loop_process.dedicated_cpu`); None leaves both to the scheduler.
    """

    def __init__(self, scenario: Scenario, period_s: float = 0.01,
                 presets: dict[str, Preset] | None = None, scene_rate_hz: float = 30.0,
                 stream_rate_hz: float = 50.0,
                 sessions_dir: str | Path | None = None,
                 access: OperatorAccess = OPEN_ACCESS, robot_url: str | None = None,
                 spin_s: float = DEFAULT_SPIN_S, loop_cpu: int | None = None,
                 robot_key: bytes | None = None, insecure_robot_link: bool = False) -> None:
        if not 0.001 <= period_s <= 1.0:
            raise ValueError(f"loop period must be in [0.001, 1] s, got {period_s}")
        self.scenario = scenario
        self.access = access
        spec = LoopSpec(live_scenario(scenario, period_s),
                        paper_presets(scenario) if presets is None else presets, robot_url,
                        spin_s, robot_key, insecure_robot_link)
        self.live_scenario = spec.scenario
        self.robot = HpsmKinematics(Path(scenario.urdf) if scenario.urdf else None)
        # The loop runs in a child process of its own (server/loop_process.py), so that
        # the web server, the scene and the recorder cannot delay it.
        self.loop = LoopProcess(spec, loop_cpu)
        self.sessions_dir = Path(sessions_dir).expanduser() if sessions_dir is not None \
            else default_sessions_dir()
        self.recording = LiveRecording(self.loop, self.sessions_dir)
        self.player = ConsolePlayer(self.sessions_dir, is_recording=self._is_recording)
        self.hub = StreamHub(_StreamFeed(self.loop, self.loop.subscribe("stream", maxlen=64),
                                         self.player),
                             self.encode_message, stream_rate_hz)
        self.stream_slots = ConnectionSlots(MAX_STREAM_CLIENTS, "state stream")
        self.viser_slots = ConnectionSlots(MAX_VISER_CLIENTS, "3D scene")
        self.scene_rate_hz = scene_rate_hz
        self.viser_server: viser.ViserServer | None = None
        # What the proxy shows viser's internal port; nothing else gets in
        # (server/viser_gate.py).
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
        tick, the replayed state (same keys, plus the live e-stop, pause and loop)."""
        replayed = self.player.current() if isinstance(item, _ReplayTick) else None
        if replayed is None:
            sample = None if isinstance(item, _ReplayTick) else item
            state = self.loop.state_dict(sample)
            if state is None:
                return encode_json({"replay": None, "recording": self.recording_summary()})
            return encode_json({**state, "replay": None,
                                "recording": self.recording_summary()})
        status = self.loop.status
        latest = self.loop.latest
        sample = replayed["sample"]
        return encode_json({
            **sample, "params": replayed["params"], "estop": status.estop,
            "paused": status.paused, "master_command": sample["master"], "preset": None,
            "loop": self.loop.stats(),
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
                                  access=self.access)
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


# ---- request bodies ---------------------------------------------------------------

# Every body (server/bodies.py) forbids unknown keys, non-finite numbers and booleans
# for numbers, and states each value's unit and range in the OpenAPI schema; a body
# outside them gets 422 and changes nothing. The ranges are wide bounds of sense: the
# twin's own checks (controller/params.py, the loop) still apply within them.


class ParamsUpdate(RequestBody):
    """A partial change of controller parameters (units in the names); keys left out or
    null keep their value."""

    strategy: Literal[STRATEGIES] | None = Field(  # type: ignore[valid-type]
        None, description="fixed (kappa = 0), adaptive (the paper's), airs (Eq. 26-27)")
    beta_mN: Number | None = Field(None, ge=0.0, le=10_000.0,
                                   description="robot-caused threshold on |tau| (mN)")
    c_mN: Number | None = Field(None, ge=0.0, le=10_000.0,
                                description="human-caused margin above beta (mN)")
    l_r: Number | None = Field(None, ge=0.0, le=100.0,
                               description="learning rate (the paper's units, dimensionless)")
    airs_C: Number | None = Field(None, ge=0.0, le=10.0,
                                  description="AIRS deceleration proportion (1 = 100 %)")
    thetadot_max_rad_s: Number | None = Field(
        None, ge=0.0, le=1.0,
        description="human-caused module's maximum rate per axis (rad/s)")
    rcm_depth_mm: Number | None = Field(
        None, gt=0.0, lt=100.0,
        description="RCM in use, this far below gimbal A on the tool axis (mm)")
    airs_variant: Literal[AIRS_VARIANTS] | None = Field(  # type: ignore[valid-type]
        None, description="stall (motion into force stops) or literal (Eq. 27 as printed)")
    lr_unit_mm_per_mN_rad2: Number | None = Field(
        None, ge=0.0, le=1.0, description="the twin's value of one unit of l_r "
                                          "(mm / (mN rad^2))")
    rotation_deadband_rad_s: Number | None = Field(
        None, ge=0.0, le=0.1,
        description="|thetadot_hat| above this counts as a rotation command (rad/s)")
    max_kappa_step_mm_per_rad: Number | None = Field(
        None, ge=0.0, le=1000.0,
        description="bound on the change of |kappa| per step (mm/rad); 0 = no bound")


class MasterCommandBody(RequestBody):
    """The virtual master's command, held until changed; keys left out are 0."""

    theta1_rad_s: Number = Field(0.0, ge=-MASTER_MAX_THETA_RAD_S, le=MASTER_MAX_THETA_RAD_S,
                                 description="rotation rate about the RCM, theta1 (rad/s)")
    theta2_rad_s: Number = Field(0.0, ge=-MASTER_MAX_THETA_RAD_S, le=MASTER_MAX_THETA_RAD_S,
                                 description="rotation rate about the RCM, theta2 (rad/s)")
    insertion_mm_s: Number = Field(0.0, ge=-MASTER_MAX_INSERTION_MM_S,
                                   le=MASTER_MAX_INSERTION_MM_S,
                                   description="insertion speed along the tool (mm/s), "
                                               "positive inwards")


class PresetBody(RequestBody):
    name: str = Field(min_length=1, max_length=64,
                      description="a preset name from GET /api/master")


AxisComponent = Annotated[Number, Field(ge=-1000.0, le=1000.0)]
# An axis is a direction: one component at least this large (the schema says so too).
MIN_AXIS_COMPONENT = 1e-6


class EyeRotationBody(RequestBody):
    """Turn the eye about its centre, from now (base frame, z up)."""

    angle_rad: Number = Field(ge=-math.pi / 2, le=math.pi / 2,
                              description="rotation angle (rad), within +-pi/2")
    axis: tuple[AxisComponent, AxisComponent, AxisComponent] = Field(
        (0.0, 1.0, 0.0), description="rotation axis through the eye centre (base frame; "
                                     f"any length, components within +-1000, one of them "
                                     f"at least {MIN_AXIS_COMPONENT:g} in magnitude)",
        json_schema_extra={"contains": {"anyOf": [{"minimum": MIN_AXIS_COMPONENT},
                                                  {"maximum": -MIN_AXIS_COMPONENT}]}})
    duration_s: Number = Field(0.5, ge=0.0, le=60.0,
                               description="ramp duration (s), 0 for a step")

    @model_validator(mode="after")
    def _axis_not_zero(self) -> EyeRotationBody:
        if max(abs(v) for v in self.axis) < MIN_AXIS_COMPONENT:
            raise ValueError(f"axis must have a component of at least "
                             f"{MIN_AXIS_COMPONENT:g} in magnitude")
        return self


# ---- the app ----------------------------------------------------------------------

# A 422 names at most this many problems, each location part cut to this length: the
# answer never echoes the input (pydantic's errors carry it, and a key's name is input).
MAX_VALIDATION_ERRORS = 20
MAX_LOCATION_CHARS = 64


def validation_detail(exc: RequestValidationError) -> list[dict[str, Any]]:
    """What was wrong with a request, without the input: location, message, type."""
    return [{"loc": [part if isinstance(part, int) else str(part)[:MAX_LOCATION_CHARS]
                     for part in error.get("loc", ())],
             "msg": str(error.get("msg", ""))[:200], "type": str(error.get("type", ""))}
            for error in exc.errors()[:MAX_VALIDATION_ERRORS]]


async def applied(future: Future[Any]) -> dict[str, Any]:
    """Wait for the loop to apply a request; map its refusal to an HTTP error."""
    try:
        return await asyncio.wait_for(asyncio.wrap_future(future), APPLY_TIMEOUT_S)
    except TimeoutError as exc:
        future.cancel()
        raise HTTPException(503, "the control loop did not apply the change in time (it "
                                 "may still take effect; read /api/state)") from exc
    except CommandRejectedError as exc:
        raise HTTPException(409, str(exc)) from exc
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc


# What a request the loop applies can answer besides 200 (`applied`).
LOOP_ERRORS = errors(409, 422, 503)


def document_presets(app: FastAPI, names: tuple[str, ...]) -> None:
    """Name, in the app's OpenAPI schema, the presets `PresetBody` takes (this console's;
    any other name is answered 422)."""
    def amend(schema: dict[str, Any]) -> None:
        preset = schema.get("components", {}).get("schemas", {}).get("PresetBody")
        if preset is not None:
            preset["properties"]["name"]["enum"] = list(names)

    amend_openapi(app, amend)


def api_router(console: Console) -> APIRouter:
    loop = console.loop
    router = APIRouter(prefix="/api", tags=["console"])

    def refuse_motion_during_replay() -> None:
        session = console.player.session_id
        if session is not None:
            raise HTTPException(409, f"the console is showing a replay of {session!r}; "
                                "leave it (POST /api/replay/stop) before moving the live twin")

    @router.get("/health", summary="liveness and a few counters (503: the loop is down)",
                responses={503: {"description": "the control loop is not running"}})
    def health() -> JSONResponse:
        latest = loop.latest
        body = {"status": "ok", "loop_running": loop.running,
                "step": None if latest is None else latest.step,
                "t_s": None if latest is None else latest.t_s,
                "stream_clients": console.hub.clients,
                "viser_clients": console.viser_clients()}
        if loop.running:
            return JSONResponse(body)
        reason = ("the control loop's process has exited: motion is stopped and every "
                  "change is refused; restart the console") if loop.died else \
            "the control loop is not running"
        return JSONResponse({**body, "status": "down", "detail": reason}, status_code=503)

    @router.get("/info", summary="scenario, loop period, strategies and presets")
    def info() -> dict[str, Any]:
        return {"scenario": console.scenario.name,
                "description": console.scenario.description,
                "period_s": loop.period_s, "strategies": list(STRATEGIES),
                "presets": {name: p.description for name, p in loop.presets.items()},
                "operator_token_required": console.access.required}

    @router.get("/state", summary="the latest sample, estop, params and loop stats")
    def state() -> Response:
        value = loop.state_dict()
        if value is None:
            raise HTTPException(503, "the control loop has not produced a sample yet")
        return Response(encode_json(value), media_type="application/json")

    @router.get("/stats", summary="loop timing and fan-out statistics")
    def stats() -> dict[str, Any]:
        return json_safe({**loop.stats(),
                          "stream": {"clients": console.hub.clients,
                                     "messages_sent": console.hub.messages_sent,
                                     "client_dropped": console.hub.client_dropped,
                                     "refused": console.stream_slots.refused},
                          "viser_clients": console.viser_clients(),
                          "viser_refused": console.viser_slots.refused})

    @router.get("/params", summary="the controller parameters in use")
    def get_params() -> dict[str, Any]:
        return loop.status.params.to_dict()

    @router.put("/params", summary="change some controller parameters (422 on bad input)",
                 responses=LOOP_ERRORS)
    async def put_params(body: ParamsUpdate) -> dict[str, Any]:
        return await applied(loop.set_params(body.model_dump(exclude_none=True),
                                             source="api"))

    @router.get("/master", summary="the held master command, the preset playing, presets")
    def get_master() -> dict[str, Any]:
        status = loop.status
        return {**command_dict(status.master), "preset": status.preset,
                "presets": {name: p.description for name, p in loop.presets.items()}}

    @router.post("/master", summary="hold a virtual-master command (ends a preset)",
                 responses=LOOP_ERRORS)
    async def post_master(body: MasterCommandBody) -> dict[str, Any]:
        if body.theta1_rad_s or body.theta2_rad_s or body.insertion_mm_s:
            refuse_motion_during_replay()
        return await applied(loop.set_master(body.theta1_rad_s, body.theta2_rad_s,
                                             body.insertion_mm_s, source="api"))

    @router.post("/master/preset", summary="play a master preset from now",
                 responses=LOOP_ERRORS)
    async def post_preset(body: PresetBody) -> dict[str, Any]:
        refuse_motion_during_replay()
        return await applied(loop.play_preset(body.name, source="api"))

    @router.post("/eye-rotation", summary="rotate the eye about its centre from now",
                 responses=LOOP_ERRORS)
    async def post_eye_rotation(body: EyeRotationBody) -> dict[str, Any]:
        refuse_motion_during_replay()
        return await applied(loop.rotate_eye(body.angle_rad, body.axis, body.duration_s,
                                             source="api"))

    @router.post("/estop", summary="latch the emergency stop",
                 responses=LOOP_ERRORS)
    async def post_estop() -> dict[str, Any]:
        return await applied(loop.estop(source="api"))

    @router.post("/estop/reset", summary="release the emergency stop",
                 responses=LOOP_ERRORS)
    async def post_estop_reset() -> dict[str, Any]:
        return await applied(loop.estop_reset(source="api"))

    @router.post("/reset", summary="reset the twin to the scenario's initial state",
                 responses=LOOP_ERRORS)
    async def post_reset() -> dict[str, Any]:
        refuse_motion_during_replay()
        return await applied(loop.reset(source="api"))

    @router.post("/reset-learning", summary="set the approximator's W and b to zero",
                 responses=LOOP_ERRORS)
    async def post_reset_learning() -> dict[str, Any]:
        return await applied(loop.reset_learning(source="api"))

    @router.post("/pause", summary="stop stepping the twin (changes still apply)",
                 responses=LOOP_ERRORS)
    async def post_pause() -> dict[str, Any]:
        return await applied(loop.set_paused(True, source="api"))

    @router.post("/resume", summary="step the twin again",
                 responses=LOOP_ERRORS)
    async def post_resume() -> dict[str, Any]:
        return await applied(loop.set_paused(False, source="api"))

    @router.websocket("/stream")
    async def stream(websocket: WebSocket) -> None:
        """The state (as GET /api/state) as one JSON text message per new sample, at up
        to the hub's rate; a client that reads slowly gets the newest state only."""
        await websocket.accept()
        with console.stream_slots.held() as free:
            if not free:
                await websocket.close(CLOSE_TRY_AGAIN_LATER, console.stream_slots.refusal())
                return
            sender = asyncio.create_task(console.hub.serve(_sender(websocket)))
            receiver = asyncio.create_task(_until_disconnect(websocket))
            await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
            for task in (sender, receiver):
                _log_unexpected(await cancel_task(task), "stream client")
        with contextlib.suppress(Exception):
            await websocket.close()

    return router


def _sender(websocket: WebSocket) -> Callable[[str | bytes], Awaitable[None]]:
    """Send one message to the client; a client uvicorn has already closed (its
    keepalive ping went unanswered) ends the sender as a disconnect. uvicorn refuses a
    send after its own close with a RuntimeError, not with a disconnect."""
    async def send(message: str | bytes) -> None:
        try:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)
        except RuntimeError as exc:
            if "after sending 'websocket.close'" not in str(exc):
                raise
            raise WebSocketDisconnect(code=1011, reason="closed by the server") from exc
    return send


def _log_unexpected(exc: BaseException | None, what: str) -> None:
    """A peer that goes away ends a pump with a disconnect; anything else is a bug."""
    if exc is not None and not isinstance(
            exc, WebSocketDisconnect | websockets.exceptions.ConnectionClosed | OSError):
        log.error("%s failed", what, exc_info=exc)


async def _until_disconnect(websocket: WebSocket) -> None:
    """Read (and drop) what a stream client sends until it goes; a message that is too
    large closes this client's socket (server/auth.py `stream_message_refusal`)."""
    with contextlib.suppress(WebSocketDisconnect):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            refusal = stream_message_refusal(message)
            if refusal is not None:
                log.warning("stream client refused: %s", refusal.reason)
                await websocket.close(code=refusal.code, reason=refusal.reason)
                return


# viser's client is one file (index.html); a few more entries leave room for others.
MAX_CACHED_VISER_ASSETS = 32


class _ViserHttpProxy:
    """Fetches viser's page and assets from its internal port (cached: they are static
    files of the installed viser). Only plain paths are asked for (`asset_path`): a
    percent-encoded '?' or an empty segment would name the same file under another
    key, and each copy of its 800 KB would stay in the cache."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self.cache: dict[tuple[str, bool], tuple[int, bytes, dict[str, str]]] = {}
        # Never route a loopback request through an HTTP proxy from the environment.
        self.opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def fetch(self, path: str, gzip_ok: bool) -> tuple[int, bytes, dict[str, str]]:
        plain = asset_path(path)
        if plain is None:
            return 404, b"not found", {"Content-Type": "text/plain"}
        key = (plain, gzip_ok)
        if key in self.cache:
            return self.cache[key]
        request = urllib.request.Request(
            f"http://127.0.0.1:{self.console.viser_port}/{plain}",
            headers={"Accept-Encoding": "gzip" if gzip_ok else "identity",
                     PROXY_HEADER: self.console.viser_secret})
        try:
            with self.opener.open(request, timeout=10) as response:
                status, body = response.status, response.read()
                headers = {k: v for k, v in response.headers.items()
                           if k.lower() in ("content-type", "content-encoding")}
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read(), {"Content-Type": "text/plain"}
        if status == 200 and len(self.cache) < MAX_CACHED_VISER_ASSETS:
            self.cache[key] = (status, body, headers)
        return status, body, headers


async def _proxy_viser_socket(websocket: WebSocket, port: int, secret: str) -> None:
    """Relay one browser websocket to viser's internal port, both ways, as it is (with
    the header that port takes from the proxy only, server/viser_gate.py)."""
    offered = list(websocket.scope.get("subprotocols", []))
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=offered or None,  # type: ignore[arg-type]
            additional_headers={PROXY_HEADER: secret},
            max_size=None, compression=None, proxy=None, open_timeout=10)
    except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
        await websocket.close(code=1011, reason="the 3D scene server is not reachable")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def downstream() -> None:
        send = _sender(websocket)
        async for message in upstream:
            await send(message)

    refused = []
    budget = ByteBudget(VISER_CLIENT_BYTES_PER_S)

    async def upstream_pump() -> None:
        # Each browser message is checked before viser sees it (server/auth.py): a
        # malformed or oversized one ends this browser's connection only.
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            refusal = viser_message_refusal(message, budget)
            if refusal is not None:
                log.warning("3D scene client refused: %s", refusal.reason)
                refused.append(refusal)
                return
            await upstream.send(message["bytes"])

    tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_pump())]
    await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for task in tasks:
        _log_unexpected(await cancel_task(task), "viser proxy")
    await upstream.close()
    code = upstream.close_code if upstream.close_code not in (None, 1005, 1006) else 1000
    reason = upstream.close_reason or ""
    if refused:
        code, reason = refused[0].code, refused[0].reason
    with contextlib.suppress(Exception):
        await websocket.close(code=code, reason=reason)


def create_app(console: Console, extra_routers: Sequence[APIRouter] = (),
               guard: GuardPolicy | None = None) -> FastAPI:
    """The FastAPI app serving `console` (which the caller starts and stops).

    guard: the host names it answers to and the body limit (server/web_guard.py);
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
        # operator token, a change without it gets 401 (server/auth.py).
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
                                            worker=console.player.worker))
    app.include_router(make_console_router(console.recording, console.player,
                                           on_replay_start=console.hold_still_for_replay))
    for router in extra_routers:
        app.include_router(router)

    assets = web_assets_dir()
    app.mount("/static", StaticFiles(directory=assets), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(assets / "index.html", media_type="text/html")

    viser_http = _ViserHttpProxy(console)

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
        with console.viser_slots.held() as free:
            if not free:  # accepted as viser's client asks, so that it sees the 1013
                offered = list(websocket.scope.get("subprotocols", []))
                await websocket.accept(subprotocol=offered[0] if offered else None)
                await websocket.close(CLOSE_TRY_AGAIN_LATER, console.viser_slots.refusal())
                return
            await _proxy_viser_socket(websocket, console.viser_port, console.viser_secret)

    return app
