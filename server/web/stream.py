"""`WS /api/stream`: the newest loop state to every websocket client.

`StreamHub` keeps one `controller.sample_buffer.SampleBuffer` on the loop, one
encoder, and a latest-value slot per client, so that a client that stops reading
only loses messages of its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import Callable
from typing import Any

from controller.sample_buffer import SampleBuffer
from server.runtime.loop_process import LoopProcess
from sessions.player import ConsolePlayer

# After a nudge, how often the hub looks for the loop's next sample (s).
NUDGED_POLL_S = 0.002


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
    """Sends the newest state to every websocket client at up to rate_hz, and at once
    after a `nudge()` (with the next sample).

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
        self._wake: asyncio.Event | None = None
        self._event_loop: asyncio.AbstractEventLoop | None = None

    @property
    def clients(self) -> int:
        return len(self._slots)

    @property
    def client_dropped(self) -> int:
        """Messages superseded before a client took them, summed over every client since
        the hub started (those that have left included): what slow clients lost."""
        # Read from the web server's worker threads while its event loop adds and
        # removes slots: a copy (one C call, under the GIL), not the set itself.
        slots = tuple(self._slots)
        return self._dropped_by_departed + sum(slot.dropped for slot in slots)

    def nudge(self) -> None:
        """Send the newest state now, not at the next period (any thread): a change an
        operator made shows on the page without waiting up to a period for it."""
        event_loop, wake = self._event_loop, self._wake
        if event_loop is not None and wake is not None:
            with contextlib.suppress(RuntimeError):  # the web server's loop has closed
                event_loop.call_soon_threadsafe(wake.set)

    async def run(self) -> None:
        """Drain the loop's buffer at rate_hz (or when nudged, as soon as it holds a
        sample) and offer the newest state to clients."""
        period = 1.0 / self.rate_hz
        event_loop = self._event_loop = asyncio.get_running_loop()
        wake = self._wake = asyncio.Event()
        nudged_until = -math.inf  # after a nudge, look for the next sample until then
        while True:
            if event_loop.time() < nudged_until:
                await asyncio.sleep(NUDGED_POLL_S)
            else:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), period)
                if wake.is_set():
                    wake.clear()
                    nudged_until = event_loop.time() + period
            items = self.buffer.drain()
            if not items or not self._slots:
                continue
            nudged_until = -math.inf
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


def json_safe(value: Any) -> Any:
    """A copy with non-finite floats replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def encode_json(value: Any) -> str:
    try:
        return json.dumps(value, allow_nan=False)
    except ValueError:
        return json.dumps(json_safe(value), allow_nan=False)


class ReplayTick:
    """Stands, in the stream hub's queue, for "send the replay's current frame"."""


REPLAY_TICK = ReplayTick()


class StreamFeed:
    """What `WS /api/stream` sends, drained by the hub as it drains a SampleBuffer: the
    loop's samples (while it is paused, its last one again, so that the page keeps
    learning the status), or while a replay is on, a replay tick at each of them. When
    the loop's process has died, its last sample once more, so that every page learns
    it (`loop.process.alive` is then false)."""

    def __init__(self, loop: LoopProcess, live: SampleBuffer[Any],
                 player: ConsolePlayer) -> None:
        self.loop = loop
        self.live = live
        self.player = player
        self._last_view: tuple[Any, ...] | None = None
        self._death_told = False

    def drain(self) -> list[Any]:
        live = self.live.drain()
        if not live and self.loop.running and self.loop.status.paused and \
                self.loop.latest is not None:
            # Paused: no sample is made, but the status can change (an e-stop, a trip):
            # the last sample again, which the page takes as "nothing new" on its traces.
            live = [self.loop.latest]
        if not live and not self._death_told and self.loop.died:
            self._death_told = True
            live = [self.loop.latest] if self.loop.latest is not None else []
        view = self.player.view_key()
        if view is None:
            self._last_view = None
            return live
        if live or view != self._last_view:
            self._last_view = view
            return [REPLAY_TICK]
        return []
