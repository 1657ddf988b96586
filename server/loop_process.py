"""The console's control loop in a child process of its own.

Why a process: Python runs one thread at a time per interpreter (the GIL). In one
process the web server, the viser scene, the recorder's writer and the stream encoders
all take it from the loop, and at 1 kHz the loop overran 9-16 % of its periods
(`rcm-console bench`). In a child process the loop has an interpreter to itself; the
parent keeps everything that talks to users, browsers and files.

`LoopProcess` offers the parent the same requests and readings as `ControlLoop`
(server/loop.py), which it runs, unchanged, in the child. Two channels join them:

- *requests* (a socket pair, as a `multiprocessing.connection.Connection`): the parent sends
  ("call", id, name, kwargs) for one of CALLS, and ("stop",); the child answers each
  call with ("reply", id, ok, value, state), where state = (version, LoopStatus,
  safety dict, stats dict); the parent keeps the highest version, so a late message
  cannot turn the status back.
- *data* (a one-way pipe): every sample and event, in the loop's order, and the state
  every STATE_PERIOD_S, as frames
  [u32 payload length][u8 kind][u64 sequence number][payload], written in batches of
  at most PIPE_BUF bytes, so each write is atomic; the child writes without blocking: if
  the parent falls behind by the pipe's capacity (about a second of samples), frames
  are dropped and counted ("pipe" in the loop's `dropped`); the loop never waits.

Sinks and listeners run on the parent's reader thread, in frame order. `attach`
(a recorder's way in) takes the twin's state in the child between two steps, together
with the sequence number of the first frame after it; the parent then hands the sink
exactly the frames from that number on, whichever channel arrives first.

If the child dies, motion stops with it (a robot's own watchdog sees the heartbeats
stop); pending and later requests fail with `CommandRejectedError` and `running` is
False.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import itertools
import logging
import multiprocessing.connection
import os
import pickle
import queue
import selectors
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from functools import partial
from typing import Any

import numpy as np

from controller.simulation import Sample
from server.loop import (
    Attachment,
    CommandRejectedError,
    EventListener,
    LoopSpec,
    LoopStatus,
    Preset,
    SampleSink,
    console_state,
)
from server.network_plant import parse_robot_url
from server.sample_rows import ROW_FLOATS, decode_sample, encode_sample
from server.stream import SampleBuffer

log = logging.getLogger(__name__)

# The ControlLoop requests the parent may call by name.
CALLS = ("set_params", "set_master", "play_preset", "rotate_eye", "estop", "estop_reset",
         "reset", "reset_learning", "set_paused", "capture", "timing")
STATE_PERIOD_S = 0.1
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 5.0
# The child's interpreter hands the GIL to its helper threads within this (s).
CHILD_SWITCH_INTERVAL_S = 0.0002

_HEADER = struct.Struct("<IBQ")
_SAMPLE, _EVENT, _STATE = 1, 2, 3
_PIPE_BUF = 4096
_PIPE_SIZE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031
_HISTORY_FRAMES = 4096
BATCH_S = 0.004


# ---- the child ----------------------------------------------------------------------

class _DataWriter:
    """The child's sink, event listener and after-tick hook: frames onto the data pipe,
    never blocking, all on the loop's thread.

    Samples go in batches of up to PIPE_BUF bytes or BATCH_S of loop time, whichever
    fills first: one write (and one wake-up of the parent) per batch instead of per
    step. An event goes out at once, with the samples before it. Every STATE_PERIOD_S
    the loop's state (status, safety, statistics) follows, also when no sample is made
    (paused, or a robot that sends nothing): on this pipe it costs the loop no hand-over
    of the interpreter lock to another thread of its own.
    """

    name = "pipe"

    def __init__(self, fd: int, state: Callable[[], Any],
                 oversize: Callable[[bytes], None]) -> None:
        self.fd = fd
        self.state = state
        self.oversize = oversize  # for a state too large for one atomic write
        self.row = np.empty(ROW_FLOATS)
        self.next_seq = 0
        self.dropped = 0
        self._batch = bytearray()
        self._batch_frames = 0
        self._batch_started_s = 0.0
        self._next_state_s = 0.0

    def sample(self, sample: Sample) -> None:
        frame = self._frame(_SAMPLE, encode_sample(sample, self.row))
        if len(self._batch) + len(frame) > _PIPE_BUF:
            self.flush()
        if not self._batch:
            self._batch_started_s = time.monotonic()
        self._batch += frame
        self._batch_frames += 1

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        self._send_now(_EVENT, pickle.dumps((kind, step, t_s, data)), what=kind)

    def after_tick(self) -> None:
        now = time.monotonic()
        if now >= self._next_state_s:
            self._next_state_s = now + STATE_PERIOD_S
            state = self.state()
            payload = pickle.dumps(state)
            if len(payload) + _HEADER.size > _PIPE_BUF:
                self.oversize(pickle.dumps(("state", state)))
            else:
                self._send_now(_STATE, payload, what="state")
        elif self._batch and now - self._batch_started_s >= BATCH_S:
            self.flush()

    def flush(self) -> None:
        if not self._batch:
            return
        try:
            os.write(self.fd, self._batch)
        except BlockingIOError:  # the parent is behind by a full pipe: drop, never wait
            self.dropped += self._batch_frames
        self._batch.clear()
        self._batch_frames = 0

    def _send_now(self, kind: int, payload: bytes, what: str) -> None:
        frame = self._frame(kind, payload)
        self.flush()
        if len(frame) > _PIPE_BUF:  # not atomic: it would interleave; no event is this big
            log.error("dropping a %d-byte %s frame (at most %d)", len(frame), what,
                      _PIPE_BUF)
            self.dropped += 1
            return
        self._batch += frame
        self._batch_frames += 1
        self.flush()

    def _frame(self, kind: int, payload: bytes) -> bytes:
        seq = self.next_seq
        self.next_seq += 1
        return _HEADER.pack(len(payload), kind, seq) + payload


def dedicated_cpu() -> int | None:
    """A CPU for the loop's process alone: the last one this process may use, if it may
    use two or more (Linux; None elsewhere or on one CPU)."""
    allowed = sorted(getattr(os, "sched_getaffinity", lambda _: set())(0))
    return allowed[-1] if len(allowed) >= 2 else None


def pin_process(cpus: set[int]) -> None:
    """Run every thread of this process, and those it starts later, on `cpus` only
    (best effort: Linux; refused or elsewhere, nothing changes)."""
    with contextlib.suppress(OSError, AttributeError):
        for thread_id in os.listdir("/proc/self/task"):  # one thread's affinity each
            os.sched_setaffinity(int(thread_id), cpus)


def _tighten_timing(cpu: int | None) -> None:
    """Best effort: the CPU `cpu` for every thread of this process, a higher priority
    and a 1 us timer slack (Linux's default slack of 50 us shows in every period). None
    of these is needed; each may be refused."""
    if cpu is not None:
        pin_process({cpu})
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, -10)
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, in ns


def child_entry() -> None:
    """The child process's entry (`python -c`, so that no user script is re-run): the
    request socket's and the data pipe's descriptors are its two arguments, and the
    first request is the `LoopSpec`."""
    requests = multiprocessing.connection.Connection(int(sys.argv[1]))
    data_fd = int(sys.argv[2])
    _, spec, cpu = requests.recv()
    _child_main(spec, cpu, requests, data_fd)


def _child_main(spec: LoopSpec, cpu: int | None,
                requests: multiprocessing.connection.Connection, data_fd: int) -> None:
    """Build the loop, run it, serve requests until told to stop (or the parent goes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which stops us
    sys.setswitchinterval(CHILD_SWITCH_INTERVAL_S)
    _tighten_timing(cpu)
    try:
        loop = spec.build()
    except Exception as exc:
        requests.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    # What exists now lives as long as the process: keep the collector from walking it
    # (a full collection of the imported modules' objects takes milliseconds).
    gc.freeze()
    os.set_blocking(data_fd, False)
    with contextlib.suppress(OSError):
        import fcntl

        fcntl.fcntl(data_fd, _F_SETPIPE_SZ, _PIPE_SIZE_BYTES)
    versions = itertools.count(1)

    def state() -> tuple[int, LoopStatus, dict[str, Any], dict[str, Any]]:
        version = next(versions)  # taken before reading, so a newer status wins
        return version, loop.status, loop.safety_state, loop.stats()

    # Replies are pickled where they are made, on the loop's thread between two steps:
    # the sender thread then only writes, and never holds the GIL the loop is waiting for.
    outbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
    writer = _DataWriter(data_fd, state, outbox.put)
    loop.add_sink(writer)
    loop.add_event_listener(writer.event)
    loop.after_tick = writer.after_tick
    sender = threading.Thread(target=_send_forever, args=(requests, outbox),
                              name="loop-sender", daemon=True)
    loop.start()
    outbox.put(pickle.dumps(("ready", state())))
    sender.start()
    try:
        while True:
            try:
                message = requests.recv()
            except (EOFError, OSError):
                break  # the parent is gone
            if message[0] == "stop":
                break
            _, call_id, name, kwargs = message
            if name not in CALLS:
                future: Future[Any] = Future()
                future.set_exception(ValueError(f"unknown loop request {name!r}"))
            elif name == "capture":
                future = loop.submit(lambda: (loop.capture(), writer.next_seq))
            elif name == "timing":  # counters only: read them now, not between steps
                future = Future()
                future.set_result(loop.timing())
            else:
                future = getattr(loop, name)(**kwargs)
            future.add_done_callback(partial(_reply, outbox, call_id, state))
    finally:
        loop.stop()
        outbox.put(None)
        sender.join(STOP_TIMEOUT_S)


def _reply(outbox: queue.SimpleQueue, call_id: int, state: Callable[[], Any],
           future: Future[Any]) -> None:
    error = future.exception()
    if error is None:
        outbox.put(pickle.dumps(("reply", call_id, True, future.result(), state())))
        return
    if not isinstance(error, ValueError | CommandRejectedError):
        error = RuntimeError(f"{type(error).__name__}: {error}")
    outbox.put(pickle.dumps(("reply", call_id, False, error, state())))


def _send_forever(requests: multiprocessing.connection.Connection,
                  outbox: queue.SimpleQueue) -> None:
    """The child's sender thread: the replies, as they come."""
    try:
        while (message := outbox.get()) is not None:
            requests.send_bytes(message)
    except (BrokenPipeError, EOFError, OSError):
        return  # the parent is gone


# ---- the parent ---------------------------------------------------------------------

class _Registered:
    """A parent-side sink or listener, fed frames numbered from_seq on."""

    def __init__(self, target: Any, from_seq: int) -> None:
        self.target = target
        self.from_seq = from_seq


class LoopProcess:
    """A `ControlLoop` (server/loop.py) run in a child process, with its API.

    spec: what the child builds the loop from. cpu: run the child on this CPU only
    (`dedicated_cpu()`; keep the caller's other work off it). Requests return `Future`s
    with the same results and errors as `ControlLoop`'s; `status`, `latest`,
    `safety_state`, `stats()` and `state_dict()` read what the child last sent (the
    status at most STATE_PERIOD_S old, and current once a request's future is done).
    """

    def __init__(self, spec: LoopSpec, cpu: int | None = None) -> None:
        self.spec = spec
        self.cpu = cpu
        self.scenario = spec.scenario
        self.presets: dict[str, Preset] = dict(spec.presets)
        self.period_s = float(spec.scenario.step_s)
        self.plant_kind = "twin" if spec.robot_url is None else \
            parse_robot_url(spec.robot_url).transport
        self.latest: Sample | None = None
        self.sink_errors = 0
        self._version = 0
        self._status: LoopStatus | None = None
        self._safety: dict[str, Any] = {}
        self._stats: dict[str, Any] = {}
        self._sinks: tuple[_Registered, ...] = ()
        self._listeners: tuple[_Registered, ...] = ()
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

    # ---- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start the child and wait until its loop runs. RuntimeError if it cannot."""
        if self._process is not None:
            raise RuntimeError("control loop already started")
        parent_socket, child_socket = socket.socketpair()
        data_read, data_write = os.pipe()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", "from server.loop_process import child_entry; "
                 "child_entry()", str(child_socket.fileno()), str(data_write)],
                pass_fds=(child_socket.fileno(), data_write), stdin=subprocess.DEVNULL,
                # numpy's BLAS must not start helper threads that compete with the loop.
                env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        finally:
            child_socket.close()
            os.close(data_write)
        self._requests = multiprocessing.connection.Connection(parent_socket.detach())
        self._data_fd = data_read
        self._requests.send(("spec", self.spec, self.cpu))
        self._reader = threading.Thread(target=self._read_forever, name="loop-reader",
                                        daemon=True)
        self._reader.start()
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
        with self._send_lock, contextlib.suppress(OSError):
            assert self._requests is not None
            self._requests.send(("stop",))
        try:
            self._process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.error("the control loop process did not stop; killing it")
            self._process.kill()
            self._process.wait(timeout_s)
        if self._reader is not None:
            self._reader.join(timeout_s)
        self._end("the control loop has stopped")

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
        except (OSError, pickle.PicklingError, TypeError) as exc:
            self._calls.pop(call_id, None)
            future.set_exception(ValueError(f"cannot send {call}: {exc}")
                                 if not isinstance(exc, OSError) else
                                 CommandRejectedError("the control loop process is gone"))
        return future

    def set_params(self, changes: dict[str, Any], source: str = "api") -> Future[Any]:
        return self._call("set_params", changes=dict(changes), source=source)

    def set_master(self, theta1_rad_s: float, theta2_rad_s: float, insertion_mm_s: float,
                   source: str = "api") -> Future[Any]:
        return self._call("set_master", theta1_rad_s=theta1_rad_s,
                          theta2_rad_s=theta2_rad_s, insertion_mm_s=insertion_mm_s,
                          source=source)

    def play_preset(self, name: str, source: str = "api") -> Future[Any]:
        return self._call("play_preset", name=name, source=source)

    def rotate_eye(self, angle_rad: float, axis: tuple[float, float, float],
                   duration_s: float, source: str = "api") -> Future[Any]:
        return self._call("rotate_eye", angle_rad=angle_rad, axis=tuple(axis),
                          duration_s=duration_s, source=source)

    def estop(self, source: str = "api") -> Future[Any]:
        return self._call("estop", source=source)

    def estop_reset(self, source: str = "api") -> Future[Any]:
        return self._call("estop_reset", source=source)

    def reset(self, source: str = "api") -> Future[Any]:
        return self._call("reset", source=source)

    def reset_learning(self, source: str = "api") -> Future[Any]:
        return self._call("reset_learning", source=source)

    def set_paused(self, paused: bool, source: str = "api") -> Future[Any]:
        return self._call("set_paused", paused=bool(paused), source=source)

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
        """Disconnect what `attach` connected; once done, neither is called again (a
        recorder may close at once)."""
        with self._delivering:  # not in the middle of handing them a frame
            self.remove_sink(sink)
            self.remove_event_listener(listener)
        future: Future[None] = Future()
        future.set_result(None)
        return future

    def add_sink(self, sink: SampleSink) -> None:
        self._sinks = (*self._sinks, _Registered(sink, 0))

    def remove_sink(self, sink: SampleSink) -> None:
        self._sinks = tuple(s for s in self._sinks if s.target is not sink)

    def subscribe(self, name: str, maxlen: int = 256) -> SampleBuffer[Sample]:
        """A new drop-oldest buffer that receives every sample from now on."""
        buffer: SampleBuffer[Sample] = SampleBuffer(name, maxlen)
        self.add_sink(buffer)
        return buffer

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
        why = "the control loop process has exited"
        try:
            while True:
                for key, _ in selector.select(timeout=1.0):
                    if key.data == "data":
                        chunk = os.read(self._data_fd, _PIPE_SIZE_BYTES)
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
        except Exception:  # pragma: no cover - a bug here must not hang the callers
            log.exception("the loop reader failed")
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
        elif kind == "state":
            self._take_state(message[1])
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
                    ) -> None:
        version, status, safety, stats = state
        if version > self._version:
            self._version = version
            self._status, self._safety, self._stats = status, safety, stats

    def _take_frames(self, pending: bytearray) -> None:
        offset = 0
        while len(pending) - offset >= _HEADER.size:
            length, kind, seq = _HEADER.unpack_from(pending, offset)
            end = offset + _HEADER.size + length
            if len(pending) < end:
                break
            payload = bytes(pending[offset + _HEADER.size:end])
            offset = end
            if kind == _STATE:
                self._take_state(pickle.loads(payload))
                continue
            item = decode_sample(payload) if kind == _SAMPLE else pickle.loads(payload)
            if kind == _SAMPLE:
                self.latest = item
            self._history.append((seq, kind, item))
            self._deliver(kind, item, self._sinks, self._listeners, seq)
        del pending[:offset]

    def _deliver(self, kind: int, item: Any, sinks: tuple[_Registered, ...],
                 listeners: tuple[_Registered, ...], seq: int | None = None) -> None:
        """Hand one frame to the sinks (a sample) or listeners (an event) due it."""
        for entry in (sinks if kind == _SAMPLE else listeners):
            if seq is not None and seq < entry.from_seq:
                continue
            try:
                if kind == _SAMPLE:
                    entry.target.sample(item)
                else:
                    entry.target(*item)
            except Exception:  # one bad sink must not stop the others
                self.sink_errors += 1
                log.exception("loop sink or listener %r failed", entry.target)

    def _end(self, why: str) -> None:
        if self._ended is None:
            self._ended = why
        for call_id in list(self._calls):
            future, _ = self._calls.pop(call_id, (None, None))
            if future is not None and future.set_running_or_notify_cancel():
                future.set_exception(CommandRejectedError(self._ended))

