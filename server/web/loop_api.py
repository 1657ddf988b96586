"""`/api/...`: the control loop's routes (health, info, state, stats, parameters,
master, presets, eye rotation, e-stop, reset, pause) and `WS /api/stream`.

One route per operator request (controller.requests REQUESTS: its path, method and
summary), with the body `server.web.bodies.body_for` makes from its definition: unknown
keys, non-finite numbers and booleans for numbers are refused, each value's unit and
range are in the OpenAPI schema, and a body outside them gets 422 and changes nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
from collections.abc import Awaitable, Callable
from concurrent.futures import Future
from typing import Any, Protocol

from fastapi import (
    APIRouter,
    FastAPI,
    HTTPException,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.responses import JSONResponse, Response

from controller.params import STRATEGIES
from controller.requests import REQUESTS, Request
from controller.scenario import Scenario
from server.runtime.loop import (
    CommandRejectedError,
    command_dict,
)
from server.runtime.loop_process import LoopProcess
from server.web.auth import OperatorAccess, client_address
from server.web.bodies import RequestBody, body_for, to_request
from server.web.browser_messages import stream_message_refusal
from server.web.close_codes import CLOSE_TRY_AGAIN_LATER
from server.web.event_log import EventLog
from server.web.responses import amend_openapi, errors
from server.web.scene_demand import SceneDemand, scene_mode_of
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
    events: EventLog
    hub: StreamHub
    stream_slots: ConnectionSlots
    viser_slots: ConnectionSlots
    scene_demand: SceneDemand

    def viser_clients(self) -> int: ...

    def scene_pose_rate_hz(self) -> float: ...


# How long an API request waits for the loop to apply its change.
APPLY_TIMEOUT_S = 3.0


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
    """Name, in the app's OpenAPI schema, the presets `PlayPresetBody` takes (this console's;
    any other name is answered 422). With none, the field says so: an empty `enum` is a
    schema no value meets, which schema tools take for an error."""
    def amend(schema: dict[str, Any]) -> None:
        preset = schema.get("components", {}).get("schemas", {}).get("PlayPresetBody")
        if preset is None:
            return
        name = preset["properties"]["name"]
        if names:
            name["enum"] = list(names)
        else:
            name["description"] = "this console has no presets: every name gets 422"

    amend_openapi(app, amend)


def route_name(request: type[Request]) -> str:
    """The route's name, and so its OpenAPI operation's: "post_estop_reset"."""
    return f"{request.method.lower()}_{request.path.strip('/').replace('/', '_')}"\
        .replace("-", "_")


def request_route(request: type[Request], loop: LoopProcess,
                  refuse_motion_during_replay: Callable[[], None]
                  ) -> Callable[..., Awaitable[dict[str, Any]]]:
    """The route of one operator request: its body (`body_for`), if any, in; the loop's
    answer out."""
    body_model = body_for(request)

    async def route(body: RequestBody | None = None) -> dict[str, Any]:
        made = to_request(request, body)
        if made.moves():
            refuse_motion_during_replay()
        return await applied(loop.request(made))

    parameters = [] if body_model is None else [
        inspect.Parameter("body", inspect.Parameter.KEYWORD_ONLY, annotation=body_model)]
    route.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        parameters, return_annotation=dict[str, Any])
    return route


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

    @router.get("/events", summary="the event log's entries after `since` (its seq)")
    def events(since: int = 0) -> dict[str, Any]:
        return json_safe(console.events.since(since))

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
                          "viser_refused": console.viser_slots.refused,
                          "scene_pose_rate_hz": console.scene_pose_rate_hz()})

    @router.get("/params", summary="the controller parameters in use")
    def get_params() -> dict[str, Any]:
        return loop.status.params.to_dict()

    @router.get("/master", summary="the held master command, the preset playing, presets")
    def get_master() -> dict[str, Any]:
        status = loop.status
        return {**command_dict(status.master), "preset": status.preset,
                "presets": {name: p.description for name, p in loop.presets.items()}}

    for request in REQUESTS:
        router.add_api_route(request.path, request_route(request, loop,
                                                         refuse_motion_during_replay),
                             methods=[request.method], summary=request.summary(),
                             responses=LOOP_ERRORS, name=route_name(request))

    @router.websocket("/stream")
    async def stream(websocket: WebSocket) -> None:
        """The state (as GET /api/state) as one JSON text message per new sample, at up
        to the hub's rate; a client that reads slowly gets the newest state only. The
        page may send its 3D view mode ({"scene_mode": ...}, server.web.scene_demand)."""
        await websocket.accept()
        with console.stream_slots.held(client_address(websocket)) as free:
            if not free:
                await websocket.close(CLOSE_TRY_AGAIN_LATER, console.stream_slots.refusal())
                return
            token = console.scene_demand.join()
            try:
                sending = asyncio.create_task(console.hub.serve(sender(websocket)))
                receiving = asyncio.create_task(until_disconnect(
                    websocket, lambda mode: console.scene_demand.say(token, mode)))
                await asyncio.wait({sending, receiving}, return_when=asyncio.FIRST_COMPLETED)
                for task in (sending, receiving):
                    log_unexpected(await cancel_task(task), "stream client")
            finally:
                console.scene_demand.leave(token)
        with contextlib.suppress(Exception):
            await websocket.close()

    return router


async def until_disconnect(websocket: WebSocket, say_mode: Callable[[str], None]) -> None:
    """Read what a stream client sends until it goes: its 3D view mode
    (server.web.scene_demand `scene_mode_of`) goes to `say_mode`; any other small
    message is dropped (the page's lifeline stays open); one that is too large closes
    this client's socket (server.web.browser_messages `stream_message_refusal`)."""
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
            with contextlib.suppress(ValueError):
                say_mode(scene_mode_of(message.get("text") or ""))
