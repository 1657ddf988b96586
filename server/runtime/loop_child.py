"""The loop's process: what `LoopProcess` (server.runtime.loop_process) runs in its child.

`child_entry` builds the `ControlLoop` from the `LoopSpec` it is sent, serves requests
from the socket pair (`CALLS`: operator requests, pickled as they are) and writes the
samples, events and state onto the one-way data pipe in frames (`FRAME_HEADER`: length,
kind, sequence number), batched by `_DataWriter`.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import itertools
import logging
import multiprocessing.connection
import os
import pickle
import queue
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from functools import partial
from typing import Any

import numpy as np

from controller.simulation import Sample
from server.runtime.cpus import FIFO_PRIORITY, pin_process, raise_priority
from server.runtime.loop import (
    CommandRejectedError,
    ControlLoop,
    LoopSpec,
    LoopStatus,
)
from server.runtime.sample_rows import ROW_FLOATS, encode_sample

log = logging.getLogger(__name__)

# What the parent may call in the child: operator requests and three of its own.
CALLS = ("request", "capture", "mark", "timing")
STATE_PERIOD_S = 0.1
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 5.0
# The child's interpreter hands the GIL to its helper threads within this (s).
CHILD_SWITCH_INTERVAL_S = 0.0002
# The loop runs at SCHED_FIFO when it spins for at most this share of its period (it
# leaves its CPU the rest); a loop that spins for longer stays at REAL_TIME_NICE.
FIFO_MAX_SPIN_SHARE = 0.5

# Samples wait at most this long (s) or this many bytes to be sent together.
BATCH_S = 0.004
BATCH_BYTES = 4096
# What the child holds for a parent that has stopped reading before it drops frames.
BACKLOG_BYTES = 1 << 20

FRAME_HEADER = struct.Struct("<IBQ")
SAMPLE_FRAME, EVENT_FRAME, STATE_FRAME = 1, 2, 3
PIPE_SIZE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031  # fcntl's F_SETPIPE_SZ (Linux): a 1 MiB pipe, about 1.9 s at 1 kHz


# ---- the child ----------------------------------------------------------------------

class _DataWriter:
    """The child's sink, event listener and after-tick hook: frames onto the data pipe,
    never blocking, all on the loop's thread (the pipe's only writer, so a write that
    the pipe takes only in part just leaves the rest for the next).

    Samples go out in batches: when BATCH_BYTES are waiting, or when the next tick would
    make the oldest BATCH_S old (at a 10 ms period, every tick). One write, and one
    wake-up of the parent, per batch instead of per step. An event goes out at once, with
    the samples before it. Every STATE_PERIOD_S the loop's state (status, safety,
    statistics) follows, also when no sample is made (paused, or a robot that sends
    nothing): sent from here it costs the loop no hand-over of the interpreter lock to
    another thread of its own. If the parent falls behind by BACKLOG_BYTES, new frames
    are dropped and counted; the loop never waits.
    """

    name = "pipe"

    def __init__(self, fd: int, period_s: float, state: Callable[[], Any]) -> None:
        self.fd = fd
        self.period_s = period_s
        self.state = state
        self.row = np.empty(ROW_FLOATS)
        self.next_seq = 0
        self.dropped = 0
        self._unsent = bytearray()
        self._oldest_s: float | None = None  # when the oldest unsent sample was made
        self._next_state_s = 0.0

    def sample(self, sample: Sample) -> None:
        if self._queue(SAMPLE_FRAME, encode_sample(sample, self.row)) and self._oldest_s is None:
            self._oldest_s = time.monotonic()
        if len(self._unsent) >= BATCH_BYTES:
            self.flush()

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        self._queue(EVENT_FRAME, pickle.dumps((kind, step, t_s, data)))
        self.flush()

    def after_tick(self) -> None:
        now = time.monotonic()
        if now >= self._next_state_s:
            self._next_state_s = now + STATE_PERIOD_S
            self._queue(STATE_FRAME, pickle.dumps(self.state()))
            self.flush()
        elif self._oldest_s is not None and now + self.period_s - self._oldest_s >= BATCH_S:
            self.flush()

    def flush(self) -> None:
        """Write what the pipe takes now; keep the rest (never wait)."""
        if not self._unsent:
            return
        try:
            written = os.write(self.fd, self._unsent)
        except BlockingIOError:
            return  # the parent is behind: the frames wait here (up to BACKLOG_BYTES)
        except OSError:  # the parent is gone; the request loop ends this process
            written = len(self._unsent)
        del self._unsent[:written]
        if not self._unsent:
            self._oldest_s = None

    def _queue(self, kind: int, payload: bytes) -> bool:
        """Append one frame (False: dropped, the backlog is full)."""
        seq = self.next_seq
        self.next_seq += 1
        if len(self._unsent) >= BACKLOG_BYTES:
            self.dropped += 1
            return False
        self._unsent += FRAME_HEADER.pack(len(payload), kind, seq)
        self._unsent += payload
        return True


def _at_fifo(loop: ControlLoop) -> bool:
    """Whether `loop` runs at SCHED_FIFO: it spins for at most FIFO_MAX_SPIN_SHARE of
    its period."""
    return loop.spin_s <= FIFO_MAX_SPIN_SHARE * loop.period_s


def _tighten_timing(cpu: int | None, loop: ControlLoop) -> None:
    """Best effort: the CPU `cpu` for every thread of this process, and a real-time
    process's priority (SCHED_FIFO when `_at_fifo`). None of these is needed; each may
    be refused."""
    if cpu is not None:
        pin_process({cpu})
    raise_priority(fifo=_at_fifo(loop))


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
    # Ctrl-C (or a SIGTERM to the whole group) stops the parent, which stops us in order.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.setswitchinterval(CHILD_SWITCH_INTERVAL_S)
    try:
        loop = spec.build()
    except Exception as exc:
        requests.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    _tighten_timing(cpu, loop)  # before any of the loop's threads starts: they inherit it
    # What exists now lives as long as the process: keep the collector from walking it
    # (a full collection of the imported modules' objects takes milliseconds).
    gc.freeze()
    os.set_blocking(data_fd, False)
    with contextlib.suppress(OSError):
        fcntl.fcntl(data_fd, _F_SETPIPE_SZ, PIPE_SIZE_BYTES)
    versions = itertools.count(1)

    def state() -> tuple[int, LoopStatus, dict[str, Any], dict[str, Any]]:
        version = next(versions)  # taken before reading, so a newer status wins
        return version, loop.status, loop.safety_state, loop.stats()

    # Replies are pickled where they are made, on the loop's thread between two steps:
    # the sender thread then only writes, and never holds the GIL the loop is waiting for.
    outbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
    writer = _DataWriter(data_fd, loop.period_s, state)
    loop.add_sink(writer)
    loop.add_event_listener(writer.event)
    loop.after_tick = writer.after_tick
    sender = threading.Thread(target=_send_forever, args=(requests, outbox),
                              name="loop-sender", daemon=True)
    loop.start()
    if _at_fifo(loop):
        # FIFO threads of one priority do not share a CPU: this thread (the requests,
        # an e-stop among them) and the sender it starts run above the loop's thread, so
        # that a tick that overruns again and again, never sleeping, cannot hold them off.
        raise_priority(fifo=True, fifo_priority=FIFO_PRIORITY + 1)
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
            future: Future[Any] = Future()
            with_state: Callable[[], Any] | None = state  # read on the loop's thread only
            try:
                if name not in CALLS:
                    raise ValueError(f"unknown loop request {name!r}")
                if name == "capture":
                    future = loop.submit(lambda: (loop.capture(), writer.next_seq))
                elif name == "mark":  # what has been sent so far, for a detach
                    future = loop.submit(lambda: (writer.flush(), writer.next_seq)[1])
                elif name == "timing":  # counters only: read them now, not between steps
                    with_state = None
                    future.set_result(loop.timing())
                else:
                    future = getattr(loop, name)(**kwargs)
            except Exception as exc:  # a malformed request: answer it, keep serving
                with_state = None
                future = Future()
                future.set_exception(exc)
            future.add_done_callback(partial(_reply, outbox, call_id, with_state))
    finally:
        loop.stop()
        writer.flush()  # the last batch, on this thread now that the loop's has ended
        outbox.put(None)
        sender.join(STOP_TIMEOUT_S)


def _reply(outbox: queue.SimpleQueue, call_id: int, state: Callable[[], Any] | None,
           future: Future[Any]) -> None:
    """Answer one request, whatever happens (the parent waits on it)."""
    error = future.exception()
    try:
        now = None if state is None else state()
        if error is None:
            outbox.put(pickle.dumps(("reply", call_id, True, future.result(), now)))
            return
    except Exception as exc:  # the answer itself failed (e.g. did not pickle)
        error, now = exc, None
    if not isinstance(error, ValueError | CommandRejectedError):
        error = RuntimeError(f"{type(error).__name__}: {error}")
    outbox.put(pickle.dumps(("reply", call_id, False, error, now)))


def _send_forever(requests: multiprocessing.connection.Connection,
                  outbox: queue.SimpleQueue) -> None:
    """The child's sender thread: the replies, as they come."""
    try:
        while (message := outbox.get()) is not None:
            requests.send_bytes(message)
    except (BrokenPipeError, EOFError, OSError):
        return  # the parent is gone


