"""Fan-out of loop samples to consumers that must never slow the loop down.

The control loop hands every `Sample` to its *sinks*: objects with `sample(sample)`
(called on the loop thread; returns at once) and, optionally, `dropped` (samples it
discarded, shown in the stats). `SampleBuffer` is the sink of a consumer on its own
thread or task (the stream, the scene, the recorder): bounded, it drops its oldest
entry when full and counts the drop, so a stalled consumer loses old samples instead
of blocking the loop.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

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
