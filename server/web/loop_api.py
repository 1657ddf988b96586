"""`/api/...`: the control loop's routes (health, info, state, stats, parameters,
master, presets, eye rotation, e-stop, reset, pause) and `WS /api/stream`.

Every body (`server.web.bodies`) forbids unknown keys, non-finite numbers and booleans
for numbers, and states each value's unit and range in the OpenAPI schema; a body
outside them gets 422 and changes nothing. The ranges are wide bounds of sense: the
twin's own checks (`controller.params`, the loop) still apply within them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from concurrent.futures import Future
from typing import Annotated, Any, Literal, Protocol

from fastapi import (
    APIRouter,
    FastAPI,
    HTTPException,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.responses import JSONResponse, Response
from pydantic import Field, model_validator

from controller.params import AIRS_VARIANTS, STRATEGIES
from controller.scenario import Scenario
from server.runtime.loop import (
    MASTER_MAX_INSERTION_MM_S,
    MASTER_MAX_THETA_RAD_S,
    CommandRejectedError,
    command_dict,
)
from server.runtime.loop_process import LoopProcess
from server.web.auth import OperatorAccess
from server.web.bodies import Number, RequestBody
from server.web.browser_messages import stream_message_refusal
from server.web.close_codes import CLOSE_TRY_AGAIN_LATER
from server.web.responses import amend_openapi, errors
from server.web.slots import ConnectionSlots
from server.web.sockets import log_unexpected, sender
from server.web.stream import StreamHub, cancel_task, encode_json, json_safe
from sessions.player import ConsolePlayer

log = logging.getLogger(__name__)


class LiveConsole(Protocol):
    """What the loop's routes use of the running console (`server.web.app.Console`)."""

    scenario: Scenario
    access: OperatorAccess
    loop: LoopProcess
    player: ConsolePlayer
    hub: StreamHub
    stream_slots: ConnectionSlots
    viser_slots: ConnectionSlots

    def viser_clients(self) -> int: ...


# How long an API request waits for the loop to apply its change.
APPLY_TIMEOUT_S = 3.0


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


def api_router(console: LiveConsole) -> APIRouter:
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
            sending = asyncio.create_task(console.hub.serve(sender(websocket)))
            receiving = asyncio.create_task(until_disconnect(websocket))
            await asyncio.wait({sending, receiving}, return_when=asyncio.FIRST_COMPLETED)
            for task in (sending, receiving):
                log_unexpected(await cancel_task(task), "stream client")
        with contextlib.suppress(Exception):
            await websocket.close()

    return router


async def until_disconnect(websocket: WebSocket) -> None:
    """Read (and drop) what a stream client sends until it goes; a message that is too
    large closes this client's socket (server.web.auth `stream_message_refusal`)."""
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
