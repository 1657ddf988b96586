"""The console's replay: one recorded session at a time, shown in place of the live twin.

`ConsolePlayer` is the one replay state that the API (`/api/replay...`), the panel, the
3D scene and the page's traces share: control (`start(session_id)`, `play`, `pause`,
`set_speed` 0.25x to 8x, `seek`, `stop`), `frame()` for the scene (a `PlayerFrame`),
`current()` for the stream, `trace(until_index)` for the page's traces, and
`resimulate(...)` for a re-run beside the recording.
Times: the player plays by session time (`position_s`, `duration_s`: s since the first
message of the file, so a replay keeps the pace it was recorded at); what it shows and
`seek` are in twin time: the sample's `t_s`, the traces' axis, and its place on the
`sessions.timeline.Timeline` (`timeline_s`; twin time with the runs between recorded
resets laid end to end). Why and how: docs/modules.md.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sessions.catalogue import Catalogue
from sessions.params_timeline import ParamsTimeline
from sessions.reader import SessionError
from sessions.replay import MAX_SPEED, MIN_SPEED, SPEEDS, Replay, ReplayFrame
from sessions.resim import check_request, prepare
from sessions.resim_worker import ResimBusyError, ResimWorker
from sessions.streamed import StreamedSession
from sessions.timeline import Timeline

log = logging.getLogger(__name__)

# The page's traces show this much twin time (web_assets/console.js TRACE_WINDOW_S).
TRACE_WINDOW_S = 20.0
# A trace window of a fast loop is thinned to at most this many points.
MAX_TRACE_POINTS = 4000


class PlayerError(RuntimeError):
    """A replay request that is not possible now (no replay on, a re-simulation already
    running, a session still being recorded): HTTP 409."""


@dataclass(frozen=True)
class PlayerFrame:
    """What the scene shows now: the replay frame, the recorded controller parameters
    in force at its sample, and which replay (session id, generation) it belongs to."""

    session_id: str
    generation: int
    frame: ReplayFrame
    params: dict[str, Any]


def trace_start(t_s: np.ndarray, resets_after: np.ndarray, until: int,
                window_s: float) -> int:
    """The first sample of a trace ending at sample `until`: twin time within window_s
    of its own, and after the last recorded reset before it."""
    run_start = 0
    k = int(np.searchsorted(resets_after, until, side="left"))
    if k > 0:
        run_start = int(resets_after[k - 1]) + 1
    run = t_s[run_start:until + 1]
    return run_start + int(np.searchsorted(run, t_s[until] - window_s, side="left"))


class _Loaded:
    """A session on the player."""

    def __init__(self, session_id: str, session: StreamedSession, replay: Replay) -> None:
        self.session_id = session_id
        self.session = session
        self.replay = replay
        self.params = ParamsTimeline(session.metadata, session.events,
                                     session.event_positions)
        self.timeline = Timeline(session.sample_t_s, session.resets_after)
        self.rerun_force_mN: np.ndarray | None = None


class ConsolePlayer:
    """The console's one replay (thread-safe).

    is_recording(path): True for the file being recorded now (it cannot be replayed yet).
    worker: the re-simulation process (one is made when not given; `close()` ends it).
    """

    def __init__(self, sessions_dir: str | Path,
                 is_recording: Callable[[Path], bool] = lambda path: False,
                 worker: ResimWorker | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.catalogue = Catalogue(sessions_dir)
        self.is_recording = is_recording
        self.worker = worker or ResimWorker()
        self.clock = clock
        self._lock = threading.RLock()
        self._loaded: _Loaded | None = None
        self.generation = 0
        self._resim: dict[str, Any] = {"status": "idle"}
        # The latest re-run's traces, thinned (sessions.compare.rerun_traces): not in
        # resim_state(), which every stream message carries.
        self._rerun_traces: dict[str, Any] | None = None
        self._resim_running = threading.Lock()
        self._opening = threading.Lock()
        self._error: str | None = None

    # ---- control -------------------------------------------------------------------

    def start(self, session_id: str) -> dict[str, Any]:
        """Show session `session_id`, paused at its start. Raises InvalidSessionIdError,
        SessionNotFoundError, SessionError (unreadable) or PlayerError (being recorded,
        or another session being opened: one is read at a time)."""
        path = self.catalogue.path(session_id)
        if self.is_recording(path):
            raise PlayerError(f"session {session_id!r} is being recorded; stop the "
                              "recording first")
        if not self._opening.acquire(blocking=False):
            raise PlayerError("another session is being opened; try again when it is on")
        try:
            session = StreamedSession.open(path)
            try:
                session.prefetch(0)
                loaded = _Loaded(session_id, session, Replay(session, self.clock))
            except BaseException:
                session.close()
                raise
        finally:
            self._opening.release()
        with self._lock:
            previous = self._loaded
            self._loaded = loaded
            self._error = None
            self.generation += 1
            if previous is None or previous.session_id != session_id:
                if self._resim.get("status") != "running":
                    self._resim = {"status": "idle"}
            else:
                loaded.rerun_force_mN = previous.rerun_force_mN
        if previous is not None:
            previous.session.close()
        self.worker.warm()  # a re-simulation is likely next; start its process now
        return self.state()

    def play(self) -> dict[str, Any]:
        with self._lock:
            self._require().replay.clock.play()
            return self.state()

    def pause(self) -> dict[str, Any]:
        with self._lock:
            self._require().replay.clock.pause()
            self.generation += 1  # the page redraws its traces at full resolution
            return self.state()

    def set_speed(self, speed: float) -> dict[str, Any]:
        """ValueError outside 0.25..8."""
        with self._lock:
            self._require().replay.clock.set_speed(speed)
            return self.state()

    def seek(self, timeline_s: float) -> dict[str, Any]:
        """Jump to the last sample at or before `timeline_s` on the replay's timeline
        (twin time, runs laid end to end; clamped to the session). ValueError if not
        finite."""
        if isinstance(timeline_s, bool) or not isinstance(timeline_s, int | float) \
                or not math.isfinite(timeline_s):
            raise ValueError(f"seek position must be a finite number of seconds, "
                             f"got {timeline_s!r}")
        with self._lock:
            loaded = self._require()
        index = loaded.timeline.index_at(float(timeline_s))
        # Read there first, on this thread, then seek: the stream, on the event loop,
        # then finds the sample cached.
        try:
            loaded.session.prefetch(index)
        except SessionError as exc:
            self._abandon(loaded, exc)
            return self.state()
        with self._lock:
            if self._loaded is not loaded:
                raise PlayerError("the replay changed during the seek; seek again")
            loaded.replay.seek(float(loaded.session.sample_times_s[index]))
            self.generation += 1
            return self.state()

    def stop(self) -> dict[str, Any]:
        """Leave the replay (back to the live twin); nothing happens if none is on."""
        with self._lock:
            previous, self._loaded = self._loaded, None
            if previous is not None:
                self.generation += 1
            state = self.state()
        if previous is not None:
            previous.session.close()
        return state

    def close(self) -> None:
        self.stop()
        self.worker.close()

    def _require(self) -> _Loaded:
        if self._loaded is None:
            raise PlayerError("no replay is on; start one with a session id")
        return self._loaded

    def _abandon(self, loaded: _Loaded, exc: SessionError) -> None:
        """The file of a replay became unreadable: leave the replay (the live twin shows
        again) and say why in `state()["error"]`."""
        with self._lock:
            if self._loaded is not loaded:
                return  # left or replaced meanwhile: its file was closed on purpose
            self._loaded = None
            self.generation += 1
            self._error = f"the replay of {loaded.session_id} stopped: {exc}"
        log.warning("replay of %s stopped: %s", loaded.session_id, exc)
        loaded.session.close()

    def _settle(self, loaded: _Loaded) -> None:
        """A replay that played to the end pauses there (Play then starts it over)."""
        clock = loaded.replay.clock
        if clock.playing and clock.at_end:
            clock.pause()
            self.generation += 1

    # ---- reading -------------------------------------------------------------------

    @property
    def active(self) -> bool:
        return self._loaded is not None

    @property
    def session_id(self) -> str | None:
        loaded = self._loaded
        return None if loaded is None else loaded.session_id

    def state(self) -> dict[str, Any]:
        """The player: {active, session, position_s, duration_s (session time), index,
        samples, t_s (the sample's twin time), end_t_s (the last sample's), timeline_s,
        timeline_start_s, timeline_end_s (on the timeline), run (from 1), runs (each
        one's start: `Timeline.runs`), playing, speed, ended, generation, speeds,
        recorded {...}, resim {...}, error (why the last replay stopped by itself, or
        None)}."""
        with self._lock:
            loaded = self._loaded
            base = {"active": loaded is not None, "generation": self.generation,
                    "error": self._error,
                    "speeds": list(SPEEDS), "min_speed": MIN_SPEED, "max_speed": MAX_SPEED,
                    "resim": self.resim_state()}
            if loaded is None:
                return {**base, "session": None, "position_s": None, "duration_s": None,
                        "index": None, "samples": 0, "playing": False, "speed": None,
                        "t_s": None, "end_t_s": None, "timeline_s": None,
                        "timeline_start_s": None, "timeline_end_s": None, "run": None,
                        "runs": [], "ended": False, "recorded": None}
            self._settle(loaded)
            clock = loaded.replay.clock
            position = clock.position_s
            index = loaded.session.index_at(position)
            timeline = loaded.timeline
            meta = loaded.session.metadata
            return {**base, "session": loaded.session_id, "position_s": position,
                    "duration_s": clock.duration_s, "index": index,
                    "samples": len(loaded.session), "playing": clock.playing,
                    "t_s": float(loaded.session.sample_t_s[index]),
                    "end_t_s": float(loaded.session.sample_t_s[-1]),
                    "timeline_s": float(timeline.position_s[index]),
                    "timeline_start_s": timeline.start_s, "timeline_end_s": timeline.end_s,
                    "run": timeline.run(index), "runs": timeline.runs(),
                    "speed": clock.speed, "ended": clock.at_end,
                    "recorded": {key: meta.get(key) for key in (
                        "scenario", "strategy", "created", "label", "source", "seed")}
                    | {"params": meta.get("params")}}

    def view_key(self) -> tuple[Any, ...] | None:
        """Changes whenever what the replay shows changes (None when none is on)."""
        with self._lock:
            loaded = self._loaded
            if loaded is None:
                return None
            self._settle(loaded)
            clock = loaded.replay.clock
            return (self.generation, loaded.session.index_at(clock.position_s),
                    clock.playing, clock.speed, self._resim.get("status"))

    def frame(self) -> PlayerFrame | None:
        """The next frame for the scene (one caller only: it advances the frame
        bookkeeping of `sessions.replay.Replay`); None when no replay is on."""
        with self._lock:
            loaded = self._loaded
            if loaded is None:
                return None
            self._settle(loaded)
            plan = loaded.replay.advance()
            generation = self.generation
        try:  # the file is read with the player unlocked: the stream waits for no disk
            frame = loaded.replay.read(plan)
        except SessionError as exc:
            self._abandon(loaded, exc)
            return None
        return PlayerFrame(loaded.session_id, generation, frame, loaded.params[frame.index])

    def current(self) -> dict[str, Any] | None:
        """For the page's stream: {sample, params, rerun_force_mN, replay}; None when no
        replay is on."""
        with self._lock:
            loaded = self._loaded
            if loaded is None:
                return None
            state = self.state()
        index = state["index"]
        rerun = loaded.rerun_force_mN
        try:
            sample = loaded.session.sample(index)
        except SessionError as exc:
            self._abandon(loaded, exc)
            return None
        return {"sample": sample, "params": loaded.params[index],
                "rerun_force_mN": None if rerun is None else float(rerun[index]),
                "replay": state}

    def events(self) -> dict[str, Any]:
        """The replayed session's events and samples: {session, generation, index (its
        `StreamedSession`: events, event_positions, event times, the samples' times and
        modules), timeline_s (each sample's place on the timeline)}. PlayerError when no
        replay is on."""
        with self._lock:
            loaded = self._require()
            generation = self.generation
        return {"session": loaded.session_id, "generation": generation,
                "index": loaded.session, "timeline_s": loaded.timeline.position_s}

    def trace(self, until_index: int | None = None,
              window_s: float = TRACE_WINDOW_S) -> dict[str, Any]:
        """The page's trace columns over the recorded twin time up to sample
        `until_index` (default: the current one): at most window_s back and not across
        a recorded reset, thinned to MAX_TRACE_POINTS. Column names as the page's:
        t, norm, beta, betaC, a, b, c, q1..q5, th1, th2, and rerun (re-run |tau|, or
        None). PlayerError when no replay is on, ValueError for a bad index."""
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        with self._lock:
            loaded = self._require()
            generation = self.generation
            if until_index is None:
                until_index = loaded.session.index_at(loaded.replay.clock.position_s)
        session = loaded.session
        if isinstance(until_index, bool) or not isinstance(until_index, int) \
                or not 0 <= until_index < len(session):
            raise ValueError(f"until_index must be within 0..{len(session) - 1}, "
                             f"got {until_index!r}")
        first = trace_start(session.sample_t_s, session.resets_after, until_index, window_s)
        stride = max(1, -(-(until_index - first + 1) // MAX_TRACE_POINTS))
        # Thin from the end, so that the newest sample is always in.
        first += (until_index - first) % stride
        indices = range(first, until_index + 1, stride)
        rerun = loaded.rerun_force_mN
        columns: dict[str, list[Any]] = {key: [] for key in (
            "t", "norm", "beta", "betaC", "a", "b", "c", "q1", "q2", "q3", "q4", "q5",
            "th1", "th2", "rerun")}
        try:
            samples = session.samples(first, until_index + 1, stride, cache=False)
        except SessionError:
            if self._loaded is not loaded:  # left or replaced meanwhile: its file closed
                raise PlayerError("the replay changed; ask for its trace again") from None
            raise
        for i, s in zip(indices, samples, strict=True):
            p = loaded.params[i]
            force = s["force_mN"]
            row = {"t": s["t_s"], "norm": force["norm"], "beta": p.get("beta_mN"),
                   "betaC": p.get("beta_mN", 0.0) + p.get("c_mN", 0.0),
                   "a": force["a"], "b": force["b"], "c": force["c"],
                   **{f"q{k + 1}": s["q_mm"][k] for k in range(5)},
                   "th1": s["theta_rad"][0], "th2": s["theta_rad"][1],
                   "rerun": None if rerun is None else float(rerun[i])}
            for key, value in row.items():
                columns[key].append(value)
        return {"session": loaded.session_id, "generation": generation,
                "until_index": until_index, "columns": columns}

    # ---- re-simulation -----------------------------------------------------------

    def resim_state(self) -> dict[str, Any]:
        """The latest re-simulation: {status: idle | running | done | error, session,
        strategy, changes, original, rerun (metrics), identical, notes, error}."""
        with self._lock:
            return dict(self._resim)

    def rerun_comparison(self, session_id: str) -> dict[str, Any]:
        """The latest re-simulation of `session_id`, done, with its re-run's traces:
        resim_state() plus "rerun_traces". PlayerError when that session has none."""
        with self._lock:
            resim, traces = dict(self._resim), self._rerun_traces
        if resim.get("session") != session_id or resim.get("status") != "done" \
                or traces is None:
            raise PlayerError(f"no re-run of {session_id!r} to compare: replay it and "
                              "re-simulate it first (the console keeps the latest re-run)")
        return {**resim, "rerun_traces": traces}

    def check_resim(self, strategy: str | None = None, overrides: list[str] | None = None,
                    session_id: str | None = None) -> dict[str, Any]:
        """Check a re-simulation of the replayed session, or of `session_id`, against its
        metadata (only that is read), changing nothing; the changes it asks for.
        ResimError for a bad strategy or override, PlayerError if no session is given,
        and what `start` raises for a bad `session_id`."""
        if session_id is None or session_id == self.session_id:
            with self._lock:
                session = self._require().session
            return prepare(session.metadata, session.path, strategy, overrides).changes
        path = self.catalogue.path(session_id)
        if self.is_recording(path):
            raise PlayerError(f"session {session_id!r} is being recorded; stop the "
                              "recording first")
        return check_request(path, strategy, overrides).changes

    def resimulate(self, strategy: str | None = None,
                   overrides: list[str] | None = None) -> dict[str, Any]:
        """Re-run the replayed session with `strategy` and `key=value` overrides (as
        `rcm-console resim --strategy --set`), and keep the re-run's |tau| for the
        overlay. Blocks until done; returns resim_state(). ResimError for a bad value
        (nothing is run, nothing changes), PlayerError if no replay is on or a
        re-simulation is running already."""
        overrides = list(overrides or [])
        changes = self.check_resim(strategy, overrides)
        with self._lock:
            loaded = self._require()
        if not self._resim_running.acquire(blocking=False):
            raise PlayerError("a re-simulation is running; wait for it to finish")
        try:
            request = {"session": loaded.session_id, "strategy": strategy,
                       "changes": changes, "overrides": overrides}
            with self._lock:
                previous, self._resim = self._resim, {"status": "running", **request}
            try:
                result = self.worker.run(str(loaded.session.path), strategy, overrides)
            except ResimBusyError as exc:  # another route's re-simulation: nothing ran
                with self._lock:
                    self._resim = previous
                raise PlayerError(str(exc)) from exc
            except Exception as exc:
                with self._lock:
                    self._resim = {"status": "error", **request, "error": str(exc)}
                raise
            overlay = result.pop("overlay")
            traces = result.pop("rerun_traces")
            with self._lock:
                self._rerun_traces = traces
                if len(overlay["rerun_force_mN"]) == len(loaded.session):
                    loaded.rerun_force_mN = np.array(overlay["rerun_force_mN"], dtype=float)
                self._resim = {"status": "done", **request, **result}
                if self._loaded is loaded:
                    self.generation += 1  # the page redraws its traces with the overlay
            return self.resim_state()
        finally:
            self._resim_running.release()
