"""Fan-out of loop samples to consumers that must never slow the loop down.

The control loop hands every `Sample` to a list of *sinks*. A sink is any object with

    sample(sample) -> None    # called on the loop thread; must return at once
    dropped: int              # optional; samples it had to discard (shown in stats)

`SampleBuffer` is the sink for a consumer that runs on its own thread or task (the
websocket stream, the viser scene updater): a bounded buffer that drops its *oldest*
entry when full and counts the drops, so a slow or stalled consumer loses old samples
instead of blocking the loop. A recorder with its own writer queue can be a sink
directly.

`StreamHub` serves `WS /api/stream`: one buffer on the loop, one encoder, and a
latest-value slot per websocket client, so that a client that stops reading only
loses messages of its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class SampleBuffer(Generic[T]):
    """Bounded, drop-oldest, thread-safe buffer: the loop pushes, a consumer drains.

    maxlen: how many entries to keep; when full, pushing drops the oldest one and
    counts it in `dropped`.
    """

    def __init__(self, name: str, maxlen: int = 256) -> None:
        if maxlen < 1:
            raise ValueError(f"buffer maxlen must be >= 1, got {maxlen}")
        self.name = name
        self.maxlen = maxlen
        self.dropped = 0
        self.pushed = 0
        self._items: deque[T] = deque()
        self._ready = threading.Condition(threading.Lock())

    def sample(self, item: T) -> None:
        """Push one entry (never blocks for longer than a list append)."""
        with self._ready:
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.pushed += 1
            self._ready.notify()

    def count_dropped(self, n: int = 1) -> None:
        """Count entries dropped elsewhere (for example after a write error)."""
        with self._ready:
            self.dropped += n

    def drain(self) -> list[T]:
        """Everything buffered, oldest first; the buffer is empty afterwards."""
        with self._ready:
            items = list(self._items)
            self._items.clear()
        return items

    def wait(self, timeout_s: float) -> bool:
        """Block up to timeout_s until something is buffered; True if it is."""
        with self._ready:
            return self._ready.wait_for(lambda: bool(self._items), timeout_s)

    def __len__(self) -> int:
        return len(self._items)


class _LatestSlot:
    """What one websocket client has not sent yet: only the newest message is kept."""

    def __init__(self) -> None:
        self.text: str | None = None
        self.dropped = 0
        self.event = asyncio.Event()

    def put(self, text: str) -> None:
        if self.text is not None:
            self.dropped += 1
        self.text = text
        self.event.set()

    async def take(self) -> str:
        await self.event.wait()
        self.event.clear()
        text, self.text = self.text, None
        assert text is not None
        return text


class StreamHub:
    """Sends the newest state to every websocket client at up to rate_hz.

    buffer: the hub's sink on the loop. encode: turns the newest sample into the
    message text (called once per tick, whatever the number of clients). Runs as
    one asyncio task on the web server's event loop (`run()`); each client is served
    by `serve(send)` with its own slot, so a client whose socket is not drained holds
    up nobody else.
    """

    def __init__(self, buffer: SampleBuffer[Any], encode: Callable[[Any], str],
                 rate_hz: float = 50.0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"stream rate must be > 0 Hz, got {rate_hz}")
        self.buffer = buffer
        self.encode = encode
        self.rate_hz = rate_hz
        self._slots: set[_LatestSlot] = set()
        self.messages_sent = 0
        self._dropped_by_departed = 0

    @property
    def clients(self) -> int:
        return len(self._slots)

    @property
    def client_dropped(self) -> int:
        """Messages superseded before a client took them, summed over every client since
        the hub started (those that have left included): what slow clients lost."""
        return self._dropped_by_departed + sum(slot.dropped for slot in self._slots)

    async def run(self) -> None:
        """Drain the loop's buffer at rate_hz and offer the newest state to clients."""
        period = 1.0 / self.rate_hz
        while True:
            await asyncio.sleep(period)
            items = self.buffer.drain()
            if not items or not self._slots:
                continue
            text = self.encode(items[-1])
            for slot in self._slots:
                slot.put(text)

    async def serve(self, send: Callable[[str], Any]) -> None:
        """Send messages to one client until `send` raises (the client went away)."""
        slot = _LatestSlot()
        self._slots.add(slot)
        try:
            while True:
                text = await slot.take()
                await send(text)
                self.messages_sent += 1
        finally:
            self._slots.discard(slot)
            self._dropped_by_departed += slot.dropped


async def cancel_task(task: asyncio.Task[Any]) -> BaseException | None:
    """Cancel a task and wait for it to end; return the exception it ended with, if it
    had already failed (a peer that went away ends its pump with one)."""
    if task.done():
        return None if task.cancelled() else task.exception()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return None
