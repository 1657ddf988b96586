"""Replay of a recorded session: where in the session a player is, frame by frame.

`ReplayClock` turns play / pause / speed (0.25x to 8x) / seek into a session time
against a monotonic clock; `Replay` couples it with a `StreamedSession` and hands the
console, at each scene update, the sample to show, the newest samples since the
previous frame (for the scene's trail) and the events crossed (to flash "eye
rotation", "e-stop"...). No threads: the console calls `frame()` from its scene task.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sessions.streamed import BLOCK_SAMPLES, StreamedSession

MIN_SPEED = 0.25
MAX_SPEED = 8.0
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
# A frame carries at most this many of the samples since the previous one (the newest).
MAX_NEW_SAMPLES = 1000


class ReplayClock:
    """Session time (s) of a player over [0, duration_s]. Starts paused at 0."""

    def __init__(self, duration_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not duration_s >= 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        self.duration_s = float(duration_s)
        self._clock = clock
        self._anchor_position_s = 0.0
        self._anchor_clock_s = clock()
        self.speed = 1.0
        self.playing = False

    @property
    def position_s(self) -> float:
        position = self._anchor_position_s
        if self.playing:
            position += (self._clock() - self._anchor_clock_s) * self.speed
        return min(max(position, 0.0), self.duration_s)

    @property
    def at_end(self) -> bool:
        return self.position_s >= self.duration_s

    def _re_anchor(self) -> None:
        self._anchor_position_s = self.position_s
        self._anchor_clock_s = self._clock()

    def play(self) -> None:
        """Play from here (from the start again when at the end)."""
        if self.at_end:
            self.seek(0.0)
        self._re_anchor()
        self.playing = True

    def pause(self) -> None:
        self._re_anchor()
        self.playing = False

    def set_speed(self, speed: float) -> None:
        """Playback speed, MIN_SPEED..MAX_SPEED times real time (ValueError outside)."""
        if isinstance(speed, bool) or not isinstance(speed, int | float) \
                or not MIN_SPEED <= speed <= MAX_SPEED:
            raise ValueError(f"replay speed must be within {MIN_SPEED}..{MAX_SPEED}, "
                             f"got {speed!r}")
        self._re_anchor()
        self.speed = float(speed)

    def seek(self, position_s: float) -> None:
        """Jump to a session time (clamped to the session)."""
        self._anchor_position_s = min(max(float(position_s), 0.0), self.duration_s)
        self._anchor_clock_s = self._clock()


@dataclass(frozen=True)
class ReplayFrame:
    """What to show now. index/sample: the current sample; time_s: the player's session
    time; new_samples: samples since the last frame, in order, at most MAX_NEW_SAMPLES
    (the newest; after a seek, those up to index); events: events crossed since the
    last frame (none after a seek); ended: the player reached the end."""

    index: int
    sample: dict[str, Any]
    time_s: float
    new_samples: list[dict[str, Any]]
    events: list[dict[str, Any]]
    ended: bool
    seeked: bool


@dataclass(frozen=True)
class FramePlan:
    """What the next frame shows, before its samples are read: the current index, the
    first new sample (first_new..index), the events crossed, and the player's state."""

    index: int
    time_s: float
    first_new: int
    events: list[dict[str, Any]]
    ended: bool
    seeked: bool
    playing: bool


class Replay:
    """A player over a streamed session."""

    def __init__(self, session: StreamedSession,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.session = session
        self.clock = ReplayClock(float(session.sample_times_s[-1]), clock)
        self._last_index: int | None = None
        self._last_time_s = 0.0
        self._seeked = True

    def seek(self, position_s: float) -> None:
        self.clock.seek(position_s)
        self._seeked = True

    def frame(self) -> ReplayFrame:
        """The next frame: `advance`, then `read`."""
        return self.read(self.advance())

    def advance(self) -> FramePlan:
        """Move the frame bookkeeping on to the player's time (no file read: a caller
        that holds a lock others wait for reads the frame after it lets go)."""
        time_s = self.clock.position_s
        index = self.session.index_at(time_s)
        last = self._last_index
        seeked = self._seeked or last is None or index < last
        first_new = 0 if seeked or last is None else last + 1
        events = [] if seeked or time_s <= self._last_time_s else \
            self.session.events_between(self._last_time_s, time_s)
        self._last_index, self._last_time_s, self._seeked = index, time_s, False
        return FramePlan(index, time_s, max(first_new, index + 1 - MAX_NEW_SAMPLES), events,
                         self.clock.at_end, seeked, self.clock.playing)

    def read(self, plan: FramePlan) -> ReplayFrame:
        """The frame of `plan`, read from the session (SessionError if it cannot be)."""
        new = self.session.samples(plan.first_new, plan.index + 1)
        sample = new[-1] if new else self.session.sample(plan.index)
        if plan.playing:  # the stream's reads, on the event loop, find it cached
            self.session.prefetch(plan.index + BLOCK_SAMPLES)
        return ReplayFrame(plan.index, sample, plan.time_s, new, plan.events, plan.ended,
                           plan.seeked)
