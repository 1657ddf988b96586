"""The console's control loop in a child process of its own.

`LoopProcess` offers the parent the same requests and readings as `ControlLoop`
(server.runtime.loop), which it runs, unchanged, in a child (server.runtime.loop_child):
requests (controller.requests, pickled) go over a socket pair, samples, events and the
state come back over a one-way pipe, on a CPU of the child's own when there are two
(server.runtime.cpus). If the child dies, motion stops with it and requests fail with
`CommandRejectedError`.
Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing.connection
import os
import pickle
import selectors
import socket
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from controller.requests import Request
from controller.sample_buffer import SampleBuffer
from controller.simulation import Sample
from server.runtime.loop import (
    Attachment,
    CommandRejectedError,
    EventListener,
    LoopSpec,
    LoopStatus,
    SampleSink,
    console_state,
)
from server.runtime.loop_child import (
    FRAME_HEADER,
    PIPE_SIZE_BYTES,
    SAMPLE_FRAME,
    START_TIMEOUT_S,
    STATE_FRAME,
    STOP_TIMEOUT_S,
)
from server.runtime.presets import Preset
from server.runtime.sample_rows import decode_sample

log = logging.getLogger(__name__)

# Frames the parent keeps to hand to a sink attached late.
_HISTORY_FRAMES = 4096
_EXITED = "the control loop process has exited"


class _Registered:
    """A parent-side sink or listener, fed the frames numbered from_seq on (and, once
    it is being detached, before until_seq)."""

    def __init__(self, target: Any, from_seq: int) -> None:
        self.target = target
        self.from_seq = from_seq
        self.until_seq: int | None = None


class LoopProcess:
    """A `ControlLoop` (server.runtime.loop) run in a child process, with its API.

    spec: what the child builds the loop from. cpu: run the child on this CPU only
    (`dedicated_cpu()`; keep the caller's other work off it). Requests return `Future`s
    with the same results and errors as `ControlLoop`'s; `status`, `latest`,
    `safety_state`, `stats()` and `state_dict()` read what the child last sent (the
    status at most STATE_PERIOD_S old, and current once a request's future is done).
    Cancelling a request's future does not reach the child: the change may still be
    applied.
    """

    def __init__(self, spec: LoopSpec, cpu: int | None = None) -> None:
        self.spec = spec
        self.cpu = cpu
        self.scenario = spec.scenario
        self.presets: dict[str, Preset] = dict(spec.presets)
        self.period_s = float(spec.scenario.step_s)
        self.plant_kind = spec.plant_kind
        self.latest: Sample | None = None
        self.sink_errors = 0
        self._version = 0
        self._status: LoopStatus | None = None
        self._safety: dict[str, Any] = {}
        self._stats: dict[str, Any] = {}
        self._sinks: tuple[_Registered, ...] = ()
        self._listeners: tuple[_Registered, ...] = ()
        self._status_listeners: tuple[Callable[[], None], ...] = ()
        self._status_pickle = b""
        self._history: deque[tuple[int, int, Any]] = deque(maxlen=_HISTORY_FRAMES)
        self._calls: dict[int, tuple[Future[Any], Callable[[Any], Any] | None]] = {}
        self._call_ids = itertools.count(1)
        self._send_lock = threading.Lock()
        # Held by the reader while it hands out frames (re-entrant: a sink may detach).
        self._delivering = threading.RLock()
        self._process: subprocess.Popen[bytes] | None = None
        self._requests: multiprocessing.connection.Connection | None = None
        self._data_fd: int | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: str | None = None
        self._ended: str | None = None
        self._stopping = False
        self._next_seq = 0  # the number of the next frame the reader expects
        self._detaching: list[tuple[int, Future[None]]] = []

    # ---- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start the child and wait until its loop runs. RuntimeError if it cannot."""
        if self._process is not None:
            raise RuntimeError("control loop already started")
        parent_socket, child_socket = socket.socketpair()
        data_read, data_write = os.pipe()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", "from server.runtime.loop_child import child_entry; "
                 "child_entry()", str(child_socket.fileno()), str(data_write)],
                pass_fds=(child_socket.fileno(), data_write), stdin=subprocess.DEVNULL,
                # numpy's BLAS must not start helper threads that compete with the loop.
                env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        except BaseException:
            parent_socket.close()
            os.close(data_read)
            raise
        finally:
            child_socket.close()
            os.close(data_write)
        self._requests = multiprocessing.connection.Connection(parent_socket.detach())
        self._data_fd = data_read
        self._reader = threading.Thread(target=self._read_forever, name="loop-reader",
                                        daemon=True)
        self._reader.start()
        with contextlib.suppress(OSError):  # a child gone at once: the reader reports it
            self._requests.send(("spec", self.spec, self.cpu))
        if not self._ready.wait(START_TIMEOUT_S) or self._start_error is not None \
                or self._ended is not None:
            why = self._start_error or self._ended or "it did not start in time"
            self.stop()
            raise RuntimeError(f"the control loop process failed: {why}")

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Stop the child (it closes the plant) and wait for it."""
        if self._process is None:
            return
        self._stopping = True
        # A caller stuck sending to a frozen child holds the lock: then kill, not wait.
        if self._send_lock.acquire(timeout=timeout_s):
            try:
                assert self._requests is not None
                with contextlib.suppress(OSError):
                    self._requests.send(("stop",))
            finally:
                self._send_lock.release()
        try:
            self._process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.error("the control loop process did not stop; killing it")
            self._kill_child()
        if self._reader is not None:
            self._reader.join(timeout_s)
        self._end("the control loop has stopped")
        if self._requests is not None:
            self._requests.close()

    def _kill_child(self) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.kill()
            self._process.wait(STOP_TIMEOUT_S)

    @property
    def died(self) -> bool:
        """Whether the child has exited without being told to stop."""
        return self._ended is not None and not self._stopping

    @property
    def running(self) -> bool:
        return self._process is not None and self._ended is None \
            and self._process.poll() is None

    # ---- requests --------------------------------------------------------------------

    def _call(self, call: str, on_reply: Callable[[Any], Any] | None = None,
              **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        if self._ended is not None or self._requests is None:
            future.set_exception(CommandRejectedError(self._ended or
                                                      "the control loop is not started"))
            return future
        call_id = next(self._call_ids)
        self._calls[call_id] = (future, on_reply)
        try:
            with self._send_lock:
                self._requests.send(("call", call_id, call, kwargs))
        except OSError:  # the child has just died; the reader will say so in a moment
            self._calls.pop(call_id, None)
            future.set_exception(CommandRejectedError(self._ended or _EXITED))
        except Exception as exc:  # the request does not pickle: a bad value
            self._calls.pop(call_id, None)
            future.set_exception(ValueError(f"cannot send {call}: {exc}"))
        return future

    def request(self, request: Request) -> Future[Any]:
        """An operator request (controller.requests), sent to the loop as it is."""
        return self._call("request", request=request)

    def timing(self) -> dict[str, Any]:
        """As `ControlLoop.timing`, read in the child (a round trip of about a period)."""
        return self._call("timing").result(START_TIMEOUT_S)

    # ---- sinks and listeners ---------------------------------------------------------

    def attach(self, sink: SampleSink, listener: EventListener) -> Future[Attachment]:
        """As `ControlLoop.attach`: the sink and listener see every sample and event
        from the captured state on."""
        def register(value: tuple[Attachment, int]) -> Attachment:
            attachment, from_seq = value
            sink_entry, listener_entry = _Registered(sink, from_seq), \
                _Registered(listener, from_seq)
            with self._delivering:
                for seq, kind, item in self._history:  # what arrived before the reply
                    if seq >= from_seq:
                        self._deliver(kind, item, (sink_entry,), (listener_entry,))
                self._sinks = (*self._sinks, sink_entry)
                self._listeners = (*self._listeners, listener_entry)
            return attachment

        return self._call("capture", on_reply=register)

    def detach(self, sink: SampleSink, listener: EventListener) -> Future[None]:
        """As `ControlLoop.detach`: the sink and listener get everything the loop made
        before the request reached it, and nothing after; once the future is done,
        neither is called again (a recorder may close at once)."""
        done: Future[None] = Future()

        def cut_at(until_seq: int) -> None:
            with self._delivering:
                for entry in (*self._sinks, *self._listeners):
                    if entry.target is sink or entry.target == listener:
                        entry.until_seq = until_seq
                self._drop_finished()
            self._detaching.append((until_seq, done))
            self._resolve_detaches()

        def unanswered(marked: Future[Any]) -> None:
            if marked.exception() is not None:
                self._cut_now(sink, listener, done)

        self._call("mark", on_reply=cut_at).add_done_callback(unanswered)
        return done

    def _cut_now(self, sink: SampleSink, listener: EventListener,
                 done: Future[None]) -> None:
        """No loop to ask (stopped or gone): disconnect at once."""
        with self._delivering:
            self.remove_sink(sink)
            self.remove_event_listener(listener)
        if not done.done():
            done.set_result(None)

    def _drop_finished(self) -> None:
        """Disconnect the entries that have had every frame before their until_seq."""
        def keep(entry: _Registered) -> bool:
            return entry.until_seq is None or entry.until_seq > self._next_seq

        self._sinks = tuple(filter(keep, self._sinks))
        self._listeners = tuple(filter(keep, self._listeners))

    def _resolve_detaches(self) -> None:
        still = []
        for until_seq, done in self._detaching:
            if until_seq <= self._next_seq:
                if not done.done():  # a caller may have given up (cancelled) meanwhile
                    done.set_result(None)
            else:
                still.append((until_seq, done))
        self._detaching = still

    def add_sink(self, sink: SampleSink) -> None:
        self._sinks = (*self._sinks, _Registered(sink, 0))

    def remove_sink(self, sink: SampleSink) -> None:
        self._sinks = tuple(s for s in self._sinks if s.target is not sink)

    def subscribe(self, name: str, maxlen: int = 256) -> SampleBuffer[Sample]:
        """A new drop-oldest buffer that receives every sample from now on."""
        buffer: SampleBuffer[Sample] = SampleBuffer(name, maxlen)
        self.add_sink(buffer)
        return buffer

    def add_status_listener(self, listener: Callable[[], None]) -> None:
        """Call `listener()` whenever `status` changes (on the reader thread, which it
        must not hold up): a reply to a request, or the child's periodic state."""
        self._status_listeners = (*self._status_listeners, listener)

    def add_event_listener(self, listener: EventListener) -> None:
        self._listeners = (*self._listeners, _Registered(listener, 0))

    def remove_event_listener(self, listener: EventListener) -> None:
        self._listeners = tuple(li for li in self._listeners if li.target != listener)

    # ---- reading (any thread) --------------------------------------------------------

    @property
    def status(self) -> LoopStatus:
        if self._status is None:
            raise RuntimeError("the control loop is not started")
        return self._status

    @property
    def safety_state(self) -> dict[str, Any]:
        return self._safety

    @property
    def steps(self) -> int:
        """Steps run, as of the child's last state message."""
        return int(self._stats.get("steps", 0))

    def stats(self) -> dict[str, Any]:
        """The child's loop statistics (as `ControlLoop.stats`), with the parent's sinks'
        drops and the process under "process"."""
        dropped = dict(self._stats.get("dropped", {}))
        for entry in self._sinks:
            sink = entry.target
            dropped[getattr(sink, "name", type(sink).__name__)] = \
                int(getattr(sink, "dropped", 0))
        process = self._process
        return {**self._stats, "dropped": dropped,
                "sink_errors": self._stats.get("sink_errors", 0) + self.sink_errors,
                "process": {"pid": None if process is None else process.pid,
                            "alive": self.running}}

    def state_dict(self, sample: Sample | None = None) -> dict[str, Any] | None:
        sample = self.latest if sample is None else sample
        if sample is None or self._status is None:
            return None
        return console_state(sample, self._status, self.stats(), self._safety)

    # ---- the reader thread -----------------------------------------------------------

    def _read_forever(self) -> None:
        assert self._requests is not None and self._data_fd is not None
        selector = selectors.DefaultSelector()
        selector.register(self._requests, selectors.EVENT_READ, "requests")
        selector.register(self._data_fd, selectors.EVENT_READ, "data")
        pending = bytearray()
        why = _EXITED
        try:
            while True:
                for key, _ in selector.select(timeout=1.0):
                    if key.data == "data":
                        chunk = os.read(self._data_fd, PIPE_SIZE_BYTES)
                        if not chunk:
                            selector.unregister(key.fileobj)
                            continue
                        pending += chunk
                        with self._delivering:
                            self._take_frames(pending)
                    else:
                        while self._requests.poll():
                            self._take_message(self._requests.recv())
                if self._process is not None and self._process.poll() is not None \
                        and not self._requests.poll():
                    break
        except (EOFError, OSError):
            pass
        except Exception:  # a bug here: nobody could reach the loop any more, so stop it
            log.exception("the loop reader failed; stopping the loop process")
            self._kill_child()
        finally:
            selector.close()
            os.close(self._data_fd)
            self._ready.set()
            code = None if self._process is None else self._process.poll()
            self._end(why if code in (None, 0) else f"{why} (exit code {code})")

    def _take_message(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "ready":
            self._take_state(message[1])
            self._ready.set()
        elif kind == "failed":
            self._start_error = message[1]
            self._ready.set()
        elif kind == "reply":
            _, call_id, ok, value, state = message
            self._take_state(state)
            future, on_reply = self._calls.pop(call_id, (None, None))
            if future is None or not future.set_running_or_notify_cancel():
                return
            if not ok:
                future.set_exception(value)
                return
            try:
                future.set_result(on_reply(value) if on_reply is not None else value)
            except Exception as exc:  # pragma: no cover - on_reply is ours
                future.set_exception(exc)

    def _take_state(self, state: tuple[int, LoopStatus, dict[str, Any], dict[str, Any]]
                    | None) -> None:
        if state is None:  # a reply that carries no state
            return
        version, status, safety, stats = state
        if version > self._version:
            self._version = version
            # LoopStatus holds arrays (no ==): its pickle says whether it changed.
            pickled = pickle.dumps(status)
            changed, self._status_pickle = pickled != self._status_pickle, pickled
            self._status, self._safety, self._stats = status, safety, stats
            if changed:
                for listener in self._status_listeners:
                    try:
                        listener()
                    except Exception:  # one bad listener must not stop the reader
                        log.exception("status listener %r failed", listener)

    def _take_frames(self, pending: bytearray) -> None:
        offset = 0
        while len(pending) - offset >= FRAME_HEADER.size:
            length, kind, seq = FRAME_HEADER.unpack_from(pending, offset)
            end = offset + FRAME_HEADER.size + length
            if len(pending) < end:
                break
            payload = bytes(pending[offset + FRAME_HEADER.size:end])
            offset = end
            self._next_seq = seq + 1
            if kind == STATE_FRAME:
                self._take_state(pickle.loads(payload))
                continue
            item = decode_sample(payload) if kind == SAMPLE_FRAME else pickle.loads(payload)
            if kind == SAMPLE_FRAME:
                self.latest = item
            self._history.append((seq, kind, item))
            self._deliver(kind, item, self._sinks, self._listeners, seq)
        del pending[:offset]
        if self._detaching:
            self._drop_finished()
            self._resolve_detaches()

    def _deliver(self, kind: int, item: Any, sinks: tuple[_Registered, ...],
                 listeners: tuple[_Registered, ...], seq: int | None = None) -> None:
        """Hand one frame to the sinks (a sample) or listeners (an event) due it."""
        for entry in (sinks if kind == SAMPLE_FRAME else listeners):
            if seq is not None and (seq < entry.from_seq or (
                    entry.until_seq is not None and seq >= entry.until_seq)):
                continue
            try:
                if kind == SAMPLE_FRAME:
                    entry.target.sample(item)
                else:
                    entry.target(*item)
            except Exception:  # one bad sink must not stop the others
                self.sink_errors += 1
                log.exception("loop sink or listener %r failed", entry.target)

    def _end(self, why: str) -> None:
        if self._ended is None:
            self._ended = why
        with self._delivering:  # nothing more will come for a detach to wait for
            self._sinks = tuple(e for e in self._sinks if e.until_seq is None)
            self._listeners = tuple(e for e in self._listeners if e.until_seq is None)
            for _, done in self._detaching:
                if not done.done():
                    done.set_result(None)
            self._detaching = []
        for call_id in list(self._calls):
            future, _ = self._calls.pop(call_id, (None, None))
            if future is not None and future.set_running_or_notify_cancel():
                future.set_exception(CommandRejectedError(self._ended))

