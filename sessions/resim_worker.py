"""Re-simulation in a process of its own, for the live console.

A re-simulation is seconds of pure-Python stepping. Run on a thread of the console's
process it would hold the GIL against the real-time control loop; in a separate
process it shares nothing with the loop but the machine. `ResimWorker` keeps one such
process (started with "spawn": forking a process that runs viser, uvicorn and the loop
threads is unsafe), started on first use or by `warm()`, and returns what the console
shows: both runs' metrics and the force overlay.
"""

from __future__ import annotations

import multiprocessing
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from sessions.compare import rerun_traces
from sessions.params_timeline import ParamsTimeline
from sessions.reader import load_session
from sessions.resim import metrics, resimulate


def resim_summary(path: str, strategy: str | None, overrides: list[str]) -> dict[str, Any]:
    """Re-simulate the session at `path`: `sessions.resim.metrics` plus
    {"overlay": {time_s, original_force_mN, rerun_force_mN}} and "rerun_traces" (the
    re-run thinned for the comparison page, `sessions.compare.rerun_traces`). Runs in
    the worker."""
    session = load_session(path)
    result = resimulate(session, strategy, overrides)
    timeline = ParamsTimeline(session.metadata, session.events, session.event_positions)
    return {**metrics(result), "overlay": result.force_overlay(),
            "rerun_traces": rerun_traces(result, timeline)}


def _ready() -> bool:
    # The new process imports this module (and the twin) to run it: a second or two,
    # spent before the first request.
    return True


class ResimWorkerError(RuntimeError):
    """The worker process died (it is replaced on the next request)."""


class ResimBusyError(RuntimeError):
    """A re-simulation is running already: one runs at a time (HTTP 409)."""


class ResimWorker:
    """One re-simulation process, used one request at a time (thread-safe): a request
    while another runs is refused, not queued, so that waiting requests cannot pile up
    on the web server's threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._busy = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"))
            return self._pool

    def warm(self) -> Future[Any]:
        """Start the process now, so that the first re-simulation does not wait for it."""
        return self._executor().submit(_ready)

    def run(self, path: str, strategy: str | None, overrides: list[str]) -> dict[str, Any]:
        """Re-simulate (blocks until done). Raises what `sessions.resim.resimulate` raises
        (ResimError, SessionError), ResimBusyError or ResimWorkerError."""
        if not self._busy.acquire(blocking=False):
            raise ResimBusyError("a re-simulation is running; try again when it is done")
        try:
            pool = self._executor()
            try:
                return pool.submit(resim_summary, path, strategy, list(overrides)).result()
            except BrokenProcessPool as exc:
                with self._lock:
                    if self._pool is pool:
                        self._pool = None
                raise ResimWorkerError("the re-simulation process stopped unexpectedly; "
                                       "try again") from exc
        finally:
            self._busy.release()

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
