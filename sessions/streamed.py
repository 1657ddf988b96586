"""A session read on demand, for replay: an index in memory, the samples from the file.

`StreamedSession.open(path)` checks the file and reads it once, keeping per sample only
its session time, log time, twin time, |tau| and module, and keeping every event.
Samples are read back from the file when asked for (`sample`, `samples`), a block at a time
through MCAP's chunk index, and only a few blocks are held, undecoded. So replaying a
session costs memory in proportion to its length in numbers, not in samples.
Thread-safe: one lock guards the open file.
"""

from __future__ import annotations

import bisect
import json
import re
import threading
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sessions.reader import SessionError, SessionReader
from sessions.schemas import SAMPLE_TOPIC

# Samples a block holds, and how many blocks stay in memory (undecoded, a few kB each).
BLOCK_SAMPLES = 512
CACHED_BLOCKS = 16

# A sample's message begins with its step and twin time (`Sample.to_dict` order): the
# twin time is read without decoding the rest; any other form is decoded whole.
_HEAD = re.compile(rb'\{"step": -?\d+, "t_s": ([-+0-9.eE]+|-?Infinity|NaN)[,}]')


# A sample's |tau|, read without decoding the rest ("kappa_norm" does not match).
_NORM = re.compile(rb'"norm": ([-+0-9.eE]+|-?Infinity|NaN)[,}]')


# A sample's module, read the same way.
_MODULE = re.compile(rb'"module": "([^"\\]*)"')


def _module(data: bytes) -> str:
    match = _MODULE.search(data)
    if match is not None:
        return match.group(1).decode()
    return str(json.loads(data)["module"])


def _norm(data: bytes) -> float:
    match = _NORM.search(data)
    if match is not None:
        return float(match.group(1))
    return float(json.loads(data)["force_mN"]["norm"])


def _twin_time(data: bytes) -> float:
    match = _HEAD.match(data)
    if match is not None:
        return float(match.group(1))
    return float(json.loads(data)["t_s"])


class StreamedSession:
    """A session file held open for replay. Build it with `open`; `close()` ends it.

    sample_times_s: session time of each sample (s, non-decreasing); sample_t_s: its
    twin time (s; it falls back at a recorded reset); sample_norm_mN: its |tau| (mN);
    sample_module: its module, as an index into module_names.
    events: decoded {kind, step, t_s, data} dicts with event_times_s (and
    event_log_times_ns, Unix ns); event_positions: how many
    samples were recorded before each event (an event at position p applies to the
    samples from p on)."""

    def __init__(self, reader: SessionReader, log_times_ns: np.ndarray, t_s: np.ndarray,
                 norm_mN: np.ndarray, modules: Sequence[str], module_codes: np.ndarray,
                 events: list[dict[str, Any]],
                 event_log_times_ns: list[int], event_positions: list[int]) -> None:
        self._reader = reader
        self._lock = threading.Lock()
        self._blocks: OrderedDict[int, list[bytes]] = OrderedDict()
        self.path = reader.path
        self.metadata = reader.metadata
        self.sample_log_times_ns = log_times_ns
        self.sample_times_s = (log_times_ns - reader.start_ns) / 1e9
        self.sample_t_s = t_s
        self.sample_norm_mN = norm_mN
        self.module_names = tuple(modules)
        self.sample_module = module_codes
        self.events = events
        self.event_log_times_ns = event_log_times_ns
        self.event_times_s = [(ns - reader.start_ns) / 1e9 for ns in event_log_times_ns]
        self.event_positions = event_positions
        # Where the twin time falls back (a reset): sample r + 1 starts a new run.
        self.resets_after = np.nonzero(np.diff(t_s) < 0)[0]

    @classmethod
    def open(cls, path: str | Path) -> StreamedSession:
        """Check `path` (as `load_session` does) and index it; SessionError on any
        problem with the file, or when it has no samples."""
        reader = SessionReader(path)
        try:
            reader.verify()
            log_times: list[int] = []
            t_s: list[float] = []
            norms: list[float] = []
            modules: dict[str, int] = {}  # a module's name -> its code
            codes: list[int] = []
            events: list[dict[str, Any]] = []
            event_log_times: list[int] = []
            positions: list[int] = []
            for topic, message in reader.messages():
                if topic == SAMPLE_TOPIC:
                    try:
                        time_s = _twin_time(message.data)
                        norm = _norm(message.data)
                        module = _module(message.data)
                    except (ValueError, KeyError, TypeError) as exc:
                        raise SessionError(f"{reader.path}: undecodable sample at log time "
                                           f"{message.log_time}: {exc}") from exc
                    log_times.append(message.log_time)
                    t_s.append(time_s)
                    norms.append(norm)
                    codes.append(modules.setdefault(module, len(modules)))
                else:
                    events.append(reader.decode(topic, message).data)
                    event_log_times.append(message.log_time)
                    positions.append(len(log_times))
            if not log_times:
                raise SessionError(f"{reader.path}: the session has no samples to replay")
            times = np.array(log_times, dtype=np.int64)
            # A sample is found in the file by its log time (the recorder makes them
            # strictly increasing).
            if np.any(np.diff(times) <= 0):
                raise SessionError(f"{reader.path}: two samples share a log time or are "
                                   "out of order; it was not written by rcm-console")
            return cls(reader, times, np.array(t_s, dtype=float),
                       np.array(norms, dtype=float), list(modules),
                       np.array(codes, dtype=np.int16), events, event_log_times,
                       positions)
        except BaseException:
            reader.close()
            raise

    def close(self) -> None:
        with self._lock:
            self._blocks.clear()
            self._reader.close()

    def __len__(self) -> int:
        return len(self.sample_log_times_ns)

    def index_at(self, time_s: float) -> int:
        """Index of the last sample at or before session time time_s (0 before the
        first)."""
        return max(0, int(np.searchsorted(self.sample_times_s, time_s, side="right")) - 1)

    def events_between(self, start_s: float, end_s: float) -> list[dict[str, Any]]:
        """Events with start_s <= time < end_s (for a replay crossing them)."""
        lo = bisect.bisect_left(self.event_times_s, start_s)
        hi = bisect.bisect_left(self.event_times_s, end_s)
        return self.events[lo:hi]

    def sample(self, index: int) -> dict[str, Any]:
        """Sample `index` as `Sample.to_dict()` made it (SessionError if the file no
        longer has it)."""
        return self.samples(index, index + 1)[0]

    def samples(self, start: int, stop: int, stride: int = 1, *,
                cache: bool = True) -> list[dict[str, Any]]:
        """Samples start, start + stride, ... before stop (clipped to the session).
        cache=False: blocks read for this are not kept (a long read, such as a trace,
        would otherwise push out the blocks the replay is playing from)."""
        start, stop = max(0, start), min(len(self), stop)
        try:
            return [json.loads(data) for data in self._raw(start, stop, stride, cache)]
        except ValueError as exc:
            raise SessionError(f"{self.path}: undecodable sample near {start}: "
                               f"{exc}") from exc

    def samples_at(self, indices: Sequence[int] | np.ndarray) -> list[dict[str, Any]]:
        """The samples of `indices` (increasing, within the session), decoded."""
        out: list[dict[str, Any]] = []
        for index in indices:
            out.extend(self.samples(int(index), int(index) + 1))
        return out

    def prefetch(self, index: int) -> None:
        """Read the block of sample `index` now (if the session has it), so that a later
        read there, on a thread that must not wait for the file, finds it cached."""
        if 0 <= index < len(self):
            self._raw(index, index + 1)

    def _raw(self, start: int, stop: int, stride: int = 1,
             cache: bool = True) -> list[bytes]:
        out: list[bytes] = []
        if stop <= start:
            return out
        for block in range(start // BLOCK_SAMPLES, (stop - 1) // BLOCK_SAMPLES + 1):
            first = block * BLOCK_SAMPLES
            with self._lock:  # one block at a time: a long read holds nobody for long
                messages = self._block(block, cache)
            # The first wanted index (start + k * stride) in this block.
            lo = start if start >= first else start + -(-(first - start) // stride) * stride
            hi = min(stop, first + len(messages))
            out.extend(messages[i - first] for i in range(lo, hi, stride))
        return out

    def _block(self, block: int, cache: bool = True) -> list[bytes]:
        cached = self._blocks.get(block)
        if cached is not None:
            if cache:
                self._blocks.move_to_end(block)
            return cached
        first = block * BLOCK_SAMPLES
        last = min(len(self), first + BLOCK_SAMPLES) - 1
        times = self.sample_log_times_ns
        messages = list(self._messages(int(times[first]), int(times[last]) + 1))
        if len(messages) != last - first + 1:
            raise SessionError(f"{self.path}: samples {first}..{last} are no longer in "
                               "the file (it changed during the replay)")
        if not cache:
            return messages
        self._blocks[block] = messages
        while len(self._blocks) > CACHED_BLOCKS:
            self._blocks.popitem(last=False)
        return messages

    def _messages(self, starting_at_ns: int, ending_before_ns: int) -> Iterator[bytes]:
        for _, message in self._reader.messages((SAMPLE_TOPIC,), starting_at_ns,
                                                ending_before_ns):
            yield bytes(message.data)
