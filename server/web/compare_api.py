"""The comparison page's read-only route (web_assets/compare.html):

    GET /api/compare?a=ID&b=ID       two recorded sessions
    GET /api/compare/rerun?a=ID      a session and the console's latest re-run of it

Both runs' traces, thinned (`sessions.compare`), and metrics: a session's as the
catalogue inspects them, a re-run's as the re-simulation computed them; the run that
is not the reference also gets the force reduction and angle range against it (the
reference: the fixed strategy's run when exactly one of them is, else A). Reading a
long session takes seconds: it runs on the server's threads, at most
MAX_COMPARISONS at once (more are answered 409), and the result is kept per file
version. Errors: 400 bad id, 404 no such session, 409 busy, being recorded or no
re-run, 422 unreadable session or query.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query

from server.web.live_api import finite
from server.web.responses import errors
from sessions.catalogue import (
    SESSION_ID_REGEX,
    Catalogue,
    InvalidSessionIdError,
    SessionNotFoundError,
)
from sessions.compare import MAX_COMPARE_POINTS, relative_to, session_traces
from sessions.player import ConsolePlayer, PlayerError
from sessions.reader import SessionError

# Comparisons read at once (each may read two long sessions), and the sessions' traces
# kept for the page's next request.
MAX_COMPARISONS = 2
CACHED_TRACES = 8

SessionIdQuery = Query(max_length=200, description="a session id from GET /api/sessions",
                       json_schema_extra={"pattern": SESSION_ID_REGEX})


def reference_index(strategies: tuple[Any, Any]) -> int:
    """Which run the other is measured against: the fixed strategy's when exactly one
    run is fixed (the paper's force reduction), else the first."""
    fixed = [s == "fixed" for s in strategies]
    return 1 if fixed == [False, True] else 0


class _TraceCache:
    """Session traces per file version (path, size, modification time), a few kept."""

    def __init__(self, size: int, max_points: int) -> None:
        self._size = size
        self._max_points = max_points
        self._lock = threading.Lock()
        self._entries: OrderedDict[tuple[Path, int, int], dict[str, Any]] = OrderedDict()

    def get(self, path: Path) -> dict[str, Any]:
        stat = path.stat()
        key = (path.resolve(), stat.st_size, stat.st_mtime_ns)
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key]
        traces = session_traces(path, self._max_points)
        with self._lock:
            self._entries[key] = traces
            while len(self._entries) > self._size:
                self._entries.popitem(last=False)
        return traces


def make_compare_router(sessions_dir: Path, player: ConsolePlayer,
                        active_paths: Callable[[], Iterable[Path]],
                        max_points: int = MAX_COMPARE_POINTS) -> APIRouter:
    """GET /api/compare over the sessions of `sessions_dir`; re-runs come from `player`
    (the console's latest re-simulation); `active_paths`: the files being recorded;
    max_points: the most points of a recorded session's traces."""
    catalogue = Catalogue(sessions_dir)
    cache = _TraceCache(CACHED_TRACES, max_points)
    slots = threading.BoundedSemaphore(MAX_COMPARISONS)
    router = APIRouter(prefix="/api", tags=["sessions"])

    def recorded_run(session_id: str) -> dict[str, Any]:
        path = catalogue.path(session_id)
        if path.resolve() in {Path(p).resolve() for p in active_paths()}:
            raise PlayerError(f"session {session_id!r} is being recorded; compare it "
                              "after the recording stops")
        inspected = catalogue.inspect(session_id)
        return {"id": session_id, "kind": "session", "title": session_id,
                "strategy": inspected["strategy"], "params": inspected["params"],
                "source": inspected["source"], "label": inspected["label"],
                "duration_s": inspected["duration_s"], "changes": None,
                "metrics": inspected["metrics"], "traces": cache.get(path)}

    def rerun_run(session_id: str, original: dict[str, Any]) -> dict[str, Any]:
        resim = player.rerun_comparison(session_id)
        changes = resim.get("changes") or {}
        what = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in changes.items())
        params = {**(original["params"] or {}),
                  **{k: v for k, v in changes.items() if k in (original["params"] or {})}}
        return {"id": session_id, "kind": "rerun",
                "title": f"re-run of {session_id}" + (f" ({what})" if what else ""),
                "strategy": (resim.get("rerun") or {}).get("strategy"), "params": params,
                "source": "resim", "label": original["label"],
                "duration_s": original["duration_s"], "changes": changes,
                "identical": resim.get("identical"), "metrics": resim.get("rerun"),
                "traces": resim["rerun_traces"]}

    def compared(first_of: Callable[[], dict[str, Any]],
                 second_of: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
        if not slots.acquire(blocking=False):
            raise HTTPException(409, f"{MAX_COMPARISONS} comparisons are being read; "
                                "try again when they are done")
        try:
            first = first_of()
            second = second_of(first)
        except InvalidSessionIdError as exc:
            raise HTTPException(400, str(exc)) from exc
        except SessionNotFoundError as exc:
            raise HTTPException(404, str(exc)) from exc
        except PlayerError as exc:
            raise HTTPException(409, str(exc)) from exc
        except SessionError as exc:
            raise HTTPException(422, str(exc)) from exc
        finally:
            slots.release()
        runs = [first, second]
        ref = reference_index((first["strategy"], second["strategy"]))
        for k, run in enumerate(runs):
            run["relative"] = None if k == ref else relative_to(run["metrics"],
                                                                  runs[ref]["metrics"])
        return finite({"runs": runs, "reference": ref})

    @router.get("/compare", summary="two sessions' traces and metrics, for the comparison "
                "page", responses=errors(400, 404, 409, 422))
    def compare(a: Annotated[str, SessionIdQuery],
                b: Annotated[str, SessionIdQuery]) -> dict[str, Any]:
        return compared(lambda: recorded_run(a), lambda first: recorded_run(b))

    @router.get("/compare/rerun", summary="a session and the console's latest re-run of "
                "it, for the comparison page", responses=errors(400, 404, 409, 422))
    def compare_rerun(a: Annotated[str, SessionIdQuery]) -> dict[str, Any]:
        return compared(lambda: recorded_run(a), lambda first: rerun_run(a, first))

    return router
