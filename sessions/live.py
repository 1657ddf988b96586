"""Recording the console's live control loop, started and stopped from the API or the panel.

`LiveRecording` owns at most one recording at a time of a running control loop
(the console's `ControlLoop` or `LoopProcess`, or anything with the same `attach`
and `detach`: a `ControlLoopLike`), and never keeps the loop waiting on a file.
`start` plugs a tap into the loop between two steps and hands what it keeps to a
`Recorder`; `stop` unplugs it and closes the file. The file of the recording in
progress is in `active_paths()`. Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from controller.events import EventKind
from sessions.catalogue import new_session_path, session_id
from sessions.recording import Recorder, RecordingError, session_metadata
from sessions.snapshot import TwinState, encode_state

log = logging.getLogger(__name__)

# How long a start or stop waits for the loop to take its request between two steps.
LOOP_TIMEOUT_S = 3.0


class ControlLoopLike(Protocol):
    """What a live recording needs of the control loop (server.runtime.loop ControlLoop)."""

    scenario: Any  # the live scenario (its seed and raw TOML go in the metadata)
    plant_kind: str  # "twin", "udp" or "tcp"

    def attach(self, sink: Any, listener: Any) -> Any: ...
    def detach(self, sink: Any, listener: Any) -> Any: ...


class RecordingStateError(RuntimeError):
    """Start while a recording is on, or stop while none is (HTTP 409)."""


class _Tap:
    """The recorder's place on the loop: keeps what arrives until the recorder exists,
    then hands it over in order, with the times it arrived, and forwards from then on.

    Called by the loop thread (`sample`, `event`); `attach` by the starting thread. The
    lock is taken by the loop only before the recorder is attached.
    """

    name = "recorder"

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._held: list[tuple[str, int, Any]] = []
        self._recorder: Recorder | None = None
        self._unknown_kinds: set[str] = set()
        self.skipped_events = 0

    @property
    def dropped(self) -> int:
        return 0 if self._recorder is None else self._recorder.dropped

    def sample(self, sample: Any) -> None:
        recorder = self._recorder
        if recorder is None:
            with self._lock:
                recorder = self._recorder
                if recorder is None:
                    self._held.append(("sample", time.time_ns(), sample))
                    return
        recorder.sample(sample)

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        if kind not in EventKind.__members__.values():
            # An event kind the session format does not know yet (a newer loop): leave
            # it out of the file rather than fail on every one; say so once per kind.
            self.skipped_events += 1
            if kind not in self._unknown_kinds:
                self._unknown_kinds.add(kind)
                log.warning("recording leaves out %r events: not a session event kind "
                            "(controller.events EventKind)", kind)
            return
        recorder = self._recorder
        if recorder is None:
            with self._lock:
                recorder = self._recorder
                if recorder is None:
                    self._held.append(("event", time.time_ns(), (kind, step, t_s, data)))
                    return
        recorder.event(kind, step, t_s, data)

    def attach(self, recorder: Recorder) -> None:
        with self._lock:
            for kind, log_time_ns, payload in self._held:
                if kind == "sample":
                    recorder.sample(payload, log_time_ns=log_time_ns)
                else:
                    recorder.event(*payload, log_time_ns=log_time_ns)
            self._held.clear()
            self._recorder = recorder


class _Active:
    """The recording in progress."""

    def __init__(self, path: Path, label: str, tap: _Tap) -> None:
        self.path = path
        self.label = label
        self.tap = tap
        self.recorder: Recorder | None = None
        self.started_wall = datetime.now(UTC)
        self.started_s = time.monotonic()


class LiveRecording:
    """Start and stop recordings of `loop` into `sessions_dir` (thread-safe).

    listeners: called (recording, source) after a recording started (True) or stopped
    (False); source: who asked (api, panel, ...)."""

    def __init__(self, loop: ControlLoopLike, sessions_dir: str | Path) -> None:
        self.loop = loop
        self.sessions_dir = Path(sessions_dir)
        self._lock = threading.Lock()  # held while starting or stopping
        self._active: _Active | None = None
        self.last: dict[str, Any] | None = None  # what the previous recording wrote
        self.listeners: list[Callable[[bool, str], None]] = []

    # ---- requests ----------------------------------------------------------------

    def start(self, label: str = "", source: str = "api") -> dict[str, Any]:
        """Start recording now; the state. RecordingStateError if one is on already,
        RecordingError if the file cannot be written (nothing is left behind then)."""
        if not isinstance(label, str):
            raise ValueError("label must be text")
        if not self._lock.acquire(blocking=False):
            raise RecordingStateError("a recording is being started or stopped; try again")
        try:
            if self._active is not None:
                raise RecordingStateError(
                    f"already recording to {self._active.path.name}; stop it first")
            try:
                path = new_session_path(self.sessions_dir, label)
            except OSError as exc:
                raise RecordingError(f"cannot create a session file in {self.sessions_dir}: "
                                     f"{exc.strerror or exc}") from exc
            try:
                self._active = self._begin(path, label)
            except BaseException:
                with contextlib.suppress(OSError):
                    path.unlink()
                raise
            self._tell(True, source)
            return self.state()
        finally:
            self._lock.release()

    def stop(self, source: str = "api") -> dict[str, Any]:
        """Stop the recording and close its file; the state (with `last` describing the
        file). RecordingStateError if none is on."""
        if not self._lock.acquire(blocking=False):
            raise RecordingStateError("a recording is being started or stopped; try again")
        try:
            active = self._active
            if active is None:
                raise RecordingStateError("no recording is on")
            self._on_loop(self.loop.detach(active.tap, active.tap.event))
            recorder = active.recorder
            assert recorder is not None
            error = None
            try:
                recorder.close()
            except RecordingError as exc:
                error = str(exc)
            self.last = {
                "id": session_id(active.path), "file": active.path.name,
                "path": str(active.path), "label": active.label,
                "duration_s": round(time.monotonic() - active.started_s, 3),
                "samples": recorder.written, "dropped": recorder.dropped,
                "events_left_out": active.tap.skipped_events, "error": error,
            }
            self._active = None
            self._tell(False, source)
            return self.state()
        finally:
            self._lock.release()

    def close(self) -> None:
        """Stop a recording that is still on (when the console shuts down)."""
        if self._active is not None:
            try:
                self.stop(source="loop")
            except (RecordingStateError, RecordingError):
                log.exception("stopping the recording at shutdown failed")

    # ---- reading -----------------------------------------------------------------

    @property
    def recording(self) -> bool:
        return self._active is not None

    def active_paths(self) -> set[Path]:
        active = self._active
        return set() if active is None else {active.path}

    def state(self) -> dict[str, Any]:
        """{recording, id, file, label, started, elapsed_s, samples, dropped, error,
        sessions_dir, last}: the recording in progress, if any, and the previous one."""
        active = self._active
        state: dict[str, Any] = {"recording": active is not None,
                                 "sessions_dir": str(self.sessions_dir), "last": self.last}
        if active is None:
            return {**state, "id": None, "file": None, "label": None, "started": None,
                    "elapsed_s": None, "samples": 0, "dropped": 0, "error": None}
        recorder = active.recorder
        error = None if recorder is None or recorder.error is None else str(recorder.error)
        return {**state, "id": session_id(active.path), "file": active.path.name,
                "label": active.label,
                "started": active.started_wall.isoformat(timespec="seconds"),
                "elapsed_s": time.monotonic() - active.started_s,
                "samples": 0 if recorder is None else recorder.written,
                "dropped": 0 if recorder is None else recorder.dropped, "error": error}

    # ---- inside --------------------------------------------------------------------

    def _tell(self, recording: bool, source: str) -> None:
        for listener in self.listeners:
            try:
                listener(recording, source)
            except Exception:  # a listener must not undo a recording's start or stop
                log.exception("recording listener %r failed", listener)

    def _begin(self, path: Path, label: str) -> _Active:
        tap = _Tap()
        loop = self.loop
        # Between two steps: the state the first recorded step starts from, and the tap,
        # in the same request so that no step falls between.
        attachment = self._on_loop(loop.attach(tap, tap.event))
        twin_state: TwinState | None = attachment.twin_state
        try:
            if twin_state is not None:
                where: dict[str, Any] = {"initial_state": encode_state(twin_state)}
            else:
                where = {"plant": loop.plant_kind}
            metadata = session_metadata(loop.scenario, attachment.params,
                                        loop.scenario.seed, source="console", label=label,
                                        held={"estop": attachment.estop,
                                              "trips": list(attachment.trips)},
                                        **where)
            recorder = Recorder(path, metadata)
        except BaseException:
            self._on_loop(loop.detach(tap, tap.event))
            raise
        tap.attach(recorder)
        active = _Active(path, label, tap)
        active.recorder = recorder
        return active

    def _on_loop(self, future: Any) -> Any:
        """Wait for a request the loop takes between two steps."""
        try:
            return future.result(LOOP_TIMEOUT_S)
        except TimeoutError as exc:
            if future.cancel():
                raise RecordingError("the control loop did not take the request in "
                                     "time") from exc
            return future.result()  # the loop has just taken it up: it ends in a moment
