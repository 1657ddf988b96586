"""HTTP routes for recording and replaying in the live console (mounted by server.web.app).

- Recording (sessions.live): GET /api/recording; POST /api/recording/start | stop.
- Replay (sessions.player): GET /api/replay; POST /api/replay/start | play | pause |
  stop | speed | seek; GET /api/replay/trace | events; POST | GET /api/replay/resim (re-run).

Errors (`http_errors`): 400 bad session id or override, 404 no such session, 409 not
possible now, 422 bad value, body or session file, 500 recording not written, 503
re-simulation failed. Bodies and details: docs/modules.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from fastapi import APIRouter, HTTPException
from pydantic import ConfigDict, Field

from server.web.bodies import Number, RequestBody
from server.web.event_log import session_entries
from server.web.responses import errors
from server.web.sessions_api import ResimRequest
from sessions.catalogue import SESSION_ID_REGEX, InvalidSessionIdError, SessionNotFoundError
from sessions.live import LiveRecording, RecordingStateError
from sessions.player import ConsolePlayer, PlayerError
from sessions.recording import RecordingError
from sessions.replay import MAX_SPEED, MIN_SPEED
from sessions.resim import ResimError
from sessions.resim_worker import ResimBusyError, ResimWorkerError

# Bodies (server.web.bodies) refuse unknown keys, non-finite numbers and booleans for
# numbers, and state each value's range in the OpenAPI schema (wide bounds of sense; the
# player's and the twin's checks still apply). ReplayResim keeps its own config.
BODY_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)
SESSION_ID = Field(max_length=200, description="a session id from GET /api/sessions",
                   json_schema_extra={"pattern": SESSION_ID_REGEX})


class RecordingStart(RequestBody):
    label: str = Field("", max_length=200,
                       description="added to the file name (letters, digits, - and _ kept)")


class ReplayStart(RequestBody):
    session: str = SESSION_ID


class ReplaySpeed(RequestBody):
    speed: Number = Field(ge=MIN_SPEED, le=MAX_SPEED,
                          description=f"times real time, {MIN_SPEED:g} to {MAX_SPEED:g}")


class ReplaySeek(RequestBody):
    timeline_s: Number = Field(ge=-1e7, le=1e7, description="a place on the replay's "
                               "timeline (s of twin time, the runs between recorded "
                               "resets laid end to end); clamped to the session")


class ReplayResim(ResimRequest):
    """`ResimRequest` (the body of POST /api/sessions/{id}/resim), of the replayed
    session or of the one named."""

    model_config = BODY_CONFIG
    session: str | None = Field(None, max_length=200,
                                description="a session id; default: the one replayed",
                                json_schema_extra={"pattern": SESSION_ID_REGEX})


def finite(value: Any) -> Any:
    """A copy with non-finite floats replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


@contextmanager
def http_errors() -> Iterator[None]:
    """Map the sessions errors to HTTP statuses (see the module docstring)."""
    try:
        yield
    except (InvalidSessionIdError, ResimError) as exc:
        raise HTTPException(400, str(exc)) from exc
    except SessionNotFoundError as exc:
        raise HTTPException(404, str(exc)) from exc
    except (PlayerError, RecordingStateError, ResimBusyError) as exc:
        raise HTTPException(409, str(exc)) from exc
    except RecordingError as exc:
        raise HTTPException(500, str(exc)) from exc
    except ResimWorkerError as exc:
        raise HTTPException(503, str(exc)) from exc
    except ValueError as exc:  # SessionError, ResimError and bad values
        raise HTTPException(422, str(exc)) from exc


def make_console_router(recording: LiveRecording, player: ConsolePlayer,
                        on_replay_start: Callable[[], None] | None = None) -> APIRouter:
    """The recording and replay routes. on_replay_start: called after a replay starts
    (the console stops the virtual master then)."""
    router = APIRouter(prefix="/api", tags=["sessions"])

    def started(state: dict[str, Any]) -> dict[str, Any]:
        if on_replay_start is not None:
            on_replay_start()
        return state

    @router.get("/recording", summary="the recording in progress and the previous one")
    def get_recording() -> dict[str, Any]:
        return finite(recording.state())

    @router.post("/recording/start", summary="start recording the live loop now",
                 responses=errors(409, 500))
    def start_recording(body: RecordingStart | None = None) -> dict[str, Any]:
        with http_errors():
            return finite(recording.start((body or RecordingStart()).label))

    @router.post("/recording/stop", summary="stop recording; the file is closed and indexed",
                 responses=errors(409, 500))
    def stop_recording() -> dict[str, Any]:
        with http_errors():
            return finite(recording.stop())

    @router.get("/replay", summary="the replay player")
    def get_replay() -> dict[str, Any]:
        return finite(player.state())

    @router.post("/replay/start", summary="replay a session in the console, paused at 0",
                 responses=errors(400, 404, 409, 422))
    def start_replay(body: ReplayStart) -> dict[str, Any]:
        with http_errors():
            return finite(started(player.start(body.session)))

    @router.post("/replay/play", summary="play the replay (from the start at the end)",
                 responses=errors(409))
    def play() -> dict[str, Any]:
        with http_errors():
            return finite(player.play())

    @router.post("/replay/pause", summary="pause the replay",
                 responses=errors(409))
    def pause() -> dict[str, Any]:
        with http_errors():
            return finite(player.pause())

    @router.post("/replay/speed", summary="replay speed, 0.25x to 8x",
                 responses=errors(409, 422))
    def speed(body: ReplaySpeed) -> dict[str, Any]:
        with http_errors():
            return finite(player.set_speed(body.speed))

    @router.post("/replay/seek", summary="jump to a place on the timeline (twin time, s)",
                 responses=errors(409, 422))
    def seek(body: ReplaySeek) -> dict[str, Any]:
        with http_errors():
            return finite(player.seek(body.timeline_s))

    @router.post("/replay/stop", summary="leave the replay: back to the live twin")
    def stop_replay() -> dict[str, Any]:
        return finite(player.stop())

    @router.get("/replay/trace", summary="trace columns up to a sample, as the page draws",
                 responses=errors(409, 422))
    def trace(until_index: int | None = None) -> dict[str, Any]:
        with http_errors():
            return finite(player.trace(until_index))

    @router.get("/replay/events", summary="the replayed session's event log",
                 responses=errors(409))
    def replay_events() -> dict[str, Any]:
        with http_errors():
            recorded = player.events()
        return finite({"session": recorded["session"], "generation": recorded["generation"],
                       "events": session_entries(recorded["index"],
                                                 recorded["timeline_s"])})

    @router.post("/replay/resim", summary="re-simulate the replayed (or given) session",
                 responses=errors(400, 404, 409, 422, 503))
    def resim(body: ReplayResim) -> dict[str, Any]:
        with http_errors():
            if body.session is not None and body.session != player.session_id:
                # A bad request must not start a replay (which stops the live master).
                player.check_resim(body.strategy, body.set, session_id=body.session)
                started(player.start(body.session))
            return finite(player.resimulate(body.strategy, body.set))

    @router.get("/replay/resim", summary="the latest re-simulation")
    def get_resim() -> dict[str, Any]:
        return finite(player.resim_state())

    return router
