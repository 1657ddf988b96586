"""HTTP routes for the sessions catalogue, for the console's FastAPI app (`make_router`):

    app.include_router(make_router(sessions_dir, active_paths=lambda: {recorder.path}))

- GET /api/sessions, GET | DELETE /api/sessions/{id}, GET /api/sessions/{id}/download;
- POST /api/sessions/{id}/resim (a `ResimRequest`): re-run metrics and a force overlay.

Errors: 400 bad id or override, 404 no such session, 409 deleting a session being recorded
or replayed, 422 bad body or unreadable session, 503 re-simulation failed. Details:
docs/modules.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.params import STRATEGIES
from server.web.responses import errors
from sessions.catalogue import (
    SESSION_ID_REGEX,
    Catalogue,
    InvalidSessionIdError,
    SessionInUseError,
    SessionNotFoundError,
)
from sessions.reader import SessionError
from sessions.resim import ResimError, check_request
from sessions.resim_worker import (
    ResimBusyError,
    ResimWorker,
    ResimWorkerError,
    resim_summary,
)

# Keys of the console's earlier re-simulation body, which took these three as numbers.
_FORMER_KEYS = ("beta_mN", "c_mN", "l_r")


class ResimRequest(BaseModel):
    """A re-simulation, the one body of every re-simulation route: another strategy
    and/or `key=value` overrides, as `rcm-console resim --strategy --set`. Given keys
    hold for the whole re-run (recorded changes of them are skipped)."""

    model_config = ConfigDict(extra="forbid")
    strategy: Literal[STRATEGIES] | None = Field(  # type: ignore[valid-type]
        None, description="fixed, adaptive or airs; default: as recorded")
    set: list[Annotated[str, Field(max_length=200)]] = Field(
        default_factory=list, max_length=32,
        description="key=value overrides, as `rcm-console resim --set`: controller keys "
                    "(beta_mN=50, c_mN=80, l_r=2) or scenario keys "
                    "(eye.rotational_stiffness_mNmm_per_rad=1e5)")

    @model_validator(mode="before")
    @classmethod
    def _not_the_former_shape(cls, body: Any) -> Any:
        if isinstance(body, dict):
            former = [key for key in _FORMER_KEYS if key in body]
            if former:
                raise ValueError(
                    f"give {', '.join(former)} as overrides: "
                    + json.dumps({"set": [f"{key}={body[key]}" for key in former]}))
        return body


# A session id in a path, as documented (an id that does not match is answered 400
# by the route itself, with the reason, not 422 by the schema).
SessionIdPath = Annotated[str, PathParam(
    description="a session id from GET /api/sessions",
    json_schema_extra={"pattern": SESSION_ID_REGEX})]


def make_router(sessions_dir: Path,
                active_paths: Callable[[], Iterable[Path]] | None = None,
                worker: ResimWorker | None = None,
                replaying: Callable[[], str | None] | None = None) -> APIRouter:
    """Routes over the sessions in `sessions_dir` (which need not exist yet).

    active_paths: returns the files being recorded right now; they are listed with
    status "recording" and cannot be deleted.
    replaying: returns the id of the session being replayed (it cannot be deleted).
    worker: where re-simulations run; the live console passes its worker process, so
    that a re-simulation never holds the GIL against its control loop (default: in the
    request's thread).
    """
    catalogue = Catalogue(sessions_dir)
    router = APIRouter()

    def active() -> set[Path]:
        return {Path(p).resolve() for p in (active_paths() if active_paths else ())}

    def path_of(session_id: str) -> Path:
        try:
            return catalogue.path(session_id)
        except InvalidSessionIdError as exc:
            raise HTTPException(status_code=400, detail=str(exc)) from exc
        except SessionNotFoundError as exc:
            raise HTTPException(status_code=404, detail=str(exc)) from exc

    @router.get("/api/sessions")
    def list_sessions() -> dict[str, Any]:
        recording = active()
        entries = []
        for entry in catalogue.list():
            if (catalogue.dir / entry["file"]).resolve() in recording:
                entry = {**entry, "status": "recording", "error": None}
            entries.append(entry)
        return {"dir": str(catalogue.dir), "sessions": entries}

    @router.get("/api/sessions/{session_id}", responses=errors(400, 404, 409, 422))
    def inspect(session_id: SessionIdPath) -> dict[str, Any]:
        path = path_of(session_id)
        if path.resolve() in active():
            raise HTTPException(status_code=409, detail=f"session {session_id!r} is being "
                                "recorded; inspect it after the recording stops")
        try:
            return catalogue.inspect(session_id)
        except SessionError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from exc

    @router.get("/api/sessions/{session_id}/download", response_class=FileResponse,
                responses={200: {"description": "the session's MCAP file",
                                 "content": {"application/octet-stream": {}}},
                           **errors(400, 404)})
    def download(session_id: SessionIdPath) -> FileResponse:
        path = path_of(session_id)
        return FileResponse(path, media_type="application/octet-stream",
                            filename=path.name)

    @router.delete("/api/sessions/{session_id}", responses=errors(400, 404, 409))
    def delete(session_id: SessionIdPath) -> dict[str, str]:
        path_of(session_id)
        try:
            catalogue.delete(session_id, recording=active(),
                             replaying=replaying() if replaying else None)
        except SessionInUseError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from exc
        except SessionNotFoundError as exc:  # deleted meanwhile
            raise HTTPException(status_code=404, detail=str(exc)) from exc
        return {"deleted": session_id}

    @router.post("/api/sessions/{session_id}/resim", responses=errors(400, 404, 409, 422, 503))
    def resim(session_id: SessionIdPath, request: ResimRequest) -> dict[str, Any]:
        path = path_of(session_id)
        try:
            check_request(path, request.strategy, request.set)  # at once, not in the worker
            if worker is None:
                return resim_summary(str(path), request.strategy, request.set)
            return worker.run(str(path), request.strategy, request.set)
        except ResimError as exc:
            raise HTTPException(status_code=400, detail=str(exc)) from exc
        except SessionError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from exc
        except ResimBusyError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from exc
        except ResimWorkerError as exc:
            raise HTTPException(status_code=503, detail=str(exc)) from exc

    return router
