"""The console's event log: a bounded ring of what happened, for the page's log panel
and its trace markers (`GET /api/events`, `GET /api/replay/events`).

`EventLog` is fed the loop's events (a listener), its samples (a sink: it derives the
module entered and left) and the recorder's starts and stops; a clamp that keeps
re-starting is one entry with a count. Each entry is JSON-ready: the twin time and wall
clock, who made it (`source`), one line of text and a few whitelisted figures; nothing
else of an event's data (no session ids or paths).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

from controller.clock import TIME_TOLERANCE_S
from controller.events import EventKind

# Entries the ring keeps (a page asks for those after the last it has).
MAX_ENTRIES = 500
# A replayed session's entries sent to the page at most (the first ones).
MAX_REPLAY_ENTRIES = 2000
# A module is entered once it has held for this much twin time: a module that flickers
# from step to step (|tau| at a threshold) would flood the log with entries.
MODULE_HOLD_S = 0.05
# A clamp that starts again with the same reasons within this much twin time of its
# previous start, with only module changes between, is counted on the same entry.
CLAMP_REPEAT_S = 1.0
# Kinds of entry that are not loop events.
MODULE = "module"
RECORDING = "recording"
# The figures of an event's data an entry keeps, by kind (the rest is left out).
KEPT_DATA: dict[str, tuple[str, ...]] = {
    EventKind.STRATEGY: ("strategy", "previous"),
    EventKind.MASTER: ("preset", "preset_ended", "reason"),
    EventKind.EYE_ROTATION: ("angle_rad", "axis", "duration_s", "scripted"),
    EventKind.RESET: ("from_t_s",),
    EventKind.PAUSE: ("paused",),
    EventKind.SAFETY_TRIP: ("reason", "detail"),
    EventKind.SAFETY_CLAMP: ("reasons", "detail", "count", "last_t_s"),
    EventKind.SAFETY_RESET: ("cleared",),
    EventKind.PLANT_LINK: ("connected", "detail"),
    MODULE: ("entered", "left"),
    RECORDING: ("recording",),
}


def _number(value: Any) -> str:
    return f"{value:g}" if isinstance(value, int | float) else str(value)


def _changes(data: dict[str, Any]) -> dict[str, Any]:
    """A params event's changes (the bare {key: value} form read the same)."""
    changes = data.get("changes", data)
    return {k: v for k, v in changes.items() if k not in ("params", "source")} \
        if isinstance(changes, dict) else {}


def describe(kind: str, data: dict[str, Any]) -> str | None:
    """One line for an event of `kind`, or None for one the log leaves out (a plain
    master command: the keyboard sends one per key)."""
    if kind == EventKind.PARAMS:
        return "params " + ", ".join(f"{k} {_number(v)}" for k, v in _changes(data).items())
    if kind == EventKind.STRATEGY:
        return f"strategy {data.get('previous')} → {data.get('strategy')}"
    if kind == EventKind.MASTER:
        if data.get("preset"):
            return f"preset {data['preset']} started"
        if data.get("preset_ended"):
            return f"preset {data['preset_ended']} ended ({data.get('reason', '')})"
        return None
    if kind == EventKind.EYE_ROTATION:
        angle = data.get("angle_rad")
        angle_text = f"{angle:.3f}" if isinstance(angle, int | float) else str(angle)
        return (f"eye rotation {angle_text} rad over "
                f"{_number(data.get('duration_s'))} s")
    if kind == EventKind.SAFETY_TRIP:
        return f"SAFETY TRIP {data.get('reason')}: {data.get('detail', '')}"
    if kind == EventKind.SAFETY_CLAMP:
        text = f"clamp {', '.join(data.get('reasons') or [])}"
        if data.get("count", 1) > 1:
            text += f" ×{data['count']} (to t {_number(round(data['last_t_s'], 2))})"
        return text
    if kind == EventKind.SAFETY_RESET:
        return f"safety reset ({', '.join(data.get('cleared') or [])})"
    if kind == EventKind.PAUSE:
        return "paused" if data.get("paused") else "resumed"
    if kind == EventKind.PLANT_LINK:
        return "robot link " + ("up" if data.get("connected") else "DOWN")
    if kind == MODULE:
        return f"module {data.get('entered')} entered ({data.get('left')} left)"
    if kind == RECORDING:
        return "recording " + ("started" if data.get("recording") else "stopped")
    return {EventKind.ESTOP: "E-STOP latched", EventKind.ESTOP_RESET: "e-stop reset",
            EventKind.RESET: "twin reset", EventKind.RESET_LEARNING: "learning reset",
            }.get(kind, kind)


@dataclass(frozen=True)
class LogEntry:
    """One line of the log. t_s: twin time; wall_s: Unix time; replaces: the entry this
    one counts on from (a repeated clamp), or None; sample: how many samples the log had
    before it (a module entry: before the sample that entered it)."""

    seq: int
    kind: str
    t_s: float
    wall_s: float
    source: str
    text: str
    data: dict[str, Any]
    replaces: int | None = None
    sample: int = 0

    def to_dict(self) -> dict[str, Any]:
        entry = {"seq": self.seq, "kind": self.kind, "t_s": self.t_s, "wall_s": self.wall_s,
                 "source": self.source, "text": self.text, "data": self.data}
        return entry if self.replaces is None else {**entry, "replaces": self.replaces}


def make_entry(seq: int, kind: str, t_s: float, wall_s: float,
               data: dict[str, Any]) -> LogEntry | None:
    """The entry for an event (None for one the log leaves out)."""
    text = describe(kind, data)
    if text is None:
        return None
    kept = {k: data[k] for k in KEPT_DATA.get(kind, ()) if k in data}
    if kind == EventKind.PARAMS:
        kept = {"changes": _changes(data)}
    return LogEntry(seq, str(kind), float(t_s), wall_s, str(data.get("source", "loop")),
                    text, kept)


class EventLog:
    """The newest `maxlen` entries (None: all), numbered from 1 (thread-safe: the loop's
    reader thread adds, the web server reads). clock: the wall clock (Unix s)."""

    def __init__(self, maxlen: int | None = MAX_ENTRIES, clock: Any = time.time) -> None:
        self._entries: deque[LogEntry] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._clock = clock
        self._module: str | None = None
        self._candidate: tuple[str, float, int] | None = None  # (module, since t_s, sample)
        self._clamp: LogEntry | None = None  # the clamp entry a repeat counts on
        self._t_s = 0.0
        self.samples = 0
        self.seq = 0

    def _add(self, kind: str, t_s: float, data: dict[str, Any],
             sample: int | None = None) -> None:
        with self._lock:
            entry = make_entry(self.seq + 1, kind, t_s, self._clock(), data)
            if entry is None:
                return
            entry = replace(entry, sample=self.samples if sample is None else sample)
            if kind == EventKind.SAFETY_CLAMP:
                entry = self._counted(entry)
                self._clamp = entry
            elif kind != MODULE:
                self._clamp = None
            self.seq = entry.seq
            self._entries.append(entry)

    def _counted(self, entry: LogEntry) -> LogEntry:
        """A clamp entry, counted on the previous one when it repeats it (which then
        leaves the ring)."""
        previous = self._clamp
        if previous is None or previous.data.get("reasons") != entry.data.get("reasons"):
            return entry
        last_t_s = previous.data.get("last_t_s", previous.t_s)
        if not 0.0 <= entry.t_s - last_t_s <= CLAMP_REPEAT_S + TIME_TOLERANCE_S:
            return entry
        if previous in self._entries:
            self._entries.remove(previous)
        data = {**previous.data, "count": previous.data.get("count", 1) + 1,
                "last_t_s": entry.t_s}
        return replace(previous, seq=entry.seq, wall_s=entry.wall_s,
                       text=str(describe(EventKind.SAFETY_CLAMP, data)), data=data,
                       replaces=previous.seq)

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        """A loop event (`EventListener`)."""
        self._add(kind, t_s, data)

    def sample(self, sample: Any) -> None:
        """A loop sample (`SampleSink`): a module that holds MODULE_HOLD_S after a
        change is an entry, at the twin time it was entered."""
        t_s, module = float(sample.t_s), str(sample.module)
        number, self.samples = self.samples, self.samples + 1
        if t_s < self._t_s:  # the twin was reset
            self._candidate = None
        self._t_s = t_s
        if self._module is None:
            self._module = module
        if module == self._module:
            self._candidate = None
            return
        if self._candidate is None or self._candidate[0] != module:
            self._candidate = (module, t_s, number)
        _, since, since_sample = self._candidate
        if t_s - since >= MODULE_HOLD_S - TIME_TOLERANCE_S:
            self._add(MODULE, since, {"entered": module, "left": self._module,
                                      "source": "loop"}, since_sample)
            self._module, self._candidate = module, None

    def recording(self, recording: bool, source: str) -> None:
        """A recording started or stopped (at the twin time of the last sample)."""
        self._add(RECORDING, self._t_s, {"recording": recording, "source": source})

    def since(self, seq: int) -> dict[str, Any]:
        """{seq: the newest entry's, events: the entries after `seq` still kept}."""
        with self._lock:
            return {"seq": self.seq,
                    "events": [e.to_dict() for e in self._entries if e.seq > seq]}

    def entries(self) -> list[LogEntry]:
        with self._lock:
            return list(self._entries)


@dataclass(frozen=True)
class RecordedSample:
    """What the log reads of a recorded sample."""

    t_s: float
    module: str


def session_entries(session: Any, timeline_s: Any) -> list[dict[str, Any]]:
    """A recorded session's log (a `sessions.streamed.StreamedSession`, or anything
    with its index: events, event_positions, event_log_times_ns, event_times_s,
    sample_t_s, sample_module, module_names, sample_log_times_ns, sample_times_s), made
    as the live
    log made it: its events and samples through an `EventLog` in recorded order, so the
    module changes and repeated clamps read as they did live. Each entry has `session_s`
    (the session time of its event, or of the sample that entered its module) and
    `timeline_s` (the place on the replay's timeline, `timeline_s` of each sample, of
    the sample it applies from); at most MAX_REPLAY_ENTRIES, the first ones."""
    wall_s = [0.0]
    log = EventLog(maxlen=None, clock=lambda: wall_s[0])
    session_s: dict[int, float] = {}  # an entry's seq -> its session time
    events = iter(zip(session.events, session.event_positions, session.event_log_times_ns,
                      session.event_times_s, strict=True))
    pending = next(events, None)
    for index in range(len(session.sample_t_s) + 1):
        while pending is not None and pending[1] <= index:
            event, _, log_ns, time_s = pending
            wall_s[0] = log_ns / 1e9
            seq = log.seq
            log.event(str(event.get("kind")), int(event.get("step", 0)),
                      float(event.get("t_s", 0.0)), dict(event.get("data") or {}))
            if log.seq != seq:
                replaced = log.entries()[-1].replaces
                session_s[log.seq] = float(time_s) if replaced is None else \
                    session_s[replaced]
            pending = next(events, None)
        if index == len(session.sample_t_s) or log.seq >= MAX_REPLAY_ENTRIES:
            break
        wall_s[0] = int(session.sample_log_times_ns[index]) / 1e9
        seq = log.seq
        log.sample(RecordedSample(float(session.sample_t_s[index]),
                                  session.module_names[session.sample_module[index]]))
        if log.seq != seq:
            entered = log.entries()[-1].sample
            session_s[log.seq] = float(session.sample_times_s[entered])
    last = len(session.sample_t_s) - 1
    return [{**entry.to_dict(), "session_s": session_s[entry.seq],
             "timeline_s": float(timeline_s[min(entry.sample, last)])}
            for entry in log.entries()[:MAX_REPLAY_ENTRIES]]
