"""The console's event log: a bounded ring of what happened, for the page's log panel
and its trace markers (`GET /api/events`, `GET /api/replay/events`).

`EventLog` is fed the loop's events (a listener), its samples (a sink: it derives the
module entered and left) and the recorder's starts and stops. Each entry is
JSON-ready: the twin time and wall clock, who made it (`source`), one line of text and a
few whitelisted figures; nothing else of an event's data (no session ids or paths).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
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
    EventKind.SAFETY_CLAMP: ("reasons", "detail"),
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
        return f"clamp {', '.join(data.get('reasons') or [])}"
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
    """One line of the log. t_s: twin time; wall_s: Unix time."""

    seq: int
    kind: str
    t_s: float
    wall_s: float
    source: str
    text: str
    data: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "kind": self.kind, "t_s": self.t_s, "wall_s": self.wall_s,
                "source": self.source, "text": self.text, "data": self.data}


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
    """The newest MAX_ENTRIES entries, numbered from 1 (thread-safe: the loop's reader
    thread adds, the web server reads). clock: the wall clock (Unix s)."""

    def __init__(self, maxlen: int = MAX_ENTRIES, clock: Any = time.time) -> None:
        self._entries: deque[LogEntry] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._clock = clock
        self._module: str | None = None
        self._candidate: tuple[str, float] | None = None  # (module, since t_s)
        self._t_s = 0.0
        self.seq = 0

    def _add(self, kind: str, t_s: float, data: dict[str, Any]) -> None:
        with self._lock:
            entry = make_entry(self.seq + 1, kind, t_s, self._clock(), data)
            if entry is not None:
                self.seq = entry.seq
                self._entries.append(entry)

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        """A loop event (`EventListener`)."""
        self._add(kind, t_s, data)

    def sample(self, sample: Any) -> None:
        """A loop sample (`SampleSink`): a module that holds MODULE_HOLD_S after a
        change is an entry, at the twin time it was entered."""
        t_s, module = float(sample.t_s), str(sample.module)
        if t_s < self._t_s:  # the twin was reset
            self._candidate = None
        self._t_s = t_s
        if self._module is None:
            self._module = module
        if module == self._module:
            self._candidate = None
            return
        if self._candidate is None or self._candidate[0] != module:
            self._candidate = (module, t_s)
        since = self._candidate[1]
        if t_s - since >= MODULE_HOLD_S - TIME_TOLERANCE_S:
            self._add(MODULE, since, {"entered": module, "left": self._module,
                                      "source": "loop"})
            self._module, self._candidate = module, None

    def recording(self, recording: bool, source: str) -> None:
        """A recording started or stopped (at the twin time of the last sample)."""
        self._add(RECORDING, self._t_s, {"recording": recording, "source": source})

    def since(self, seq: int) -> dict[str, Any]:
        """{seq: the newest entry's, events: the entries after `seq` still kept}."""
        with self._lock:
            return {"seq": self.seq,
                    "events": [e.to_dict() for e in self._entries if e.seq > seq]}


def session_entries(events: list[dict[str, Any]], log_times_ns: list[int],
                    times_s: list[float]) -> list[dict[str, Any]]:
    """A recorded session's events ({kind, step, t_s, data}, each one's log time, Unix
    ns, and session time) as log entries with `session_s`, at most MAX_REPLAY_ENTRIES."""
    entries: list[dict[str, Any]] = []
    for event, log_ns, time_s in zip(events, log_times_ns, times_s, strict=True):
        entry = make_entry(len(entries) + 1, str(event.get("kind")),
                           float(event.get("t_s", 0.0)), log_ns / 1e9,
                           dict(event.get("data") or {}))
        if entry is not None:
            entries.append({**entry.to_dict(), "session_s": time_s})
            if len(entries) >= MAX_REPLAY_ENTRIES:
                break
    return entries
