"""Reading session files: metadata, samples and events, by time.

`SessionReader` keeps the file open and reads only the chunks a query needs (through
MCAP's chunk index), for scrubbing long sessions: `sample_at(time_s)`,
`records(start_s, end_s)`, `messages(...)` undecoded. `load_session` reads a whole
session into memory as a `Session` (samples as dicts equal to `Sample.to_dict()`,
events, and their session times), which is what re-simulation uses; replay reads its
session as it plays (`sessions.streamed.StreamedSession`).

Session time: seconds since the first message of the file (see sessions.recording).
Every problem with a file (not MCAP, cut short, not a session, undecodable message)
raises SessionError with a message that names the file and what to do.
"""

from __future__ import annotations

import bisect
import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Message
from mcap.writer import MCAP0_MAGIC

from controller.simulation import Sample
from controller.step import OperatorCommand
from sessions.schemas import (
    EVENT_TOPIC,
    SAMPLE_TOPIC,
    SESSION_METADATA_NAME,
    SUMMARY_METADATA_NAME,
)

# What reading a damaged file can raise inside the mcap package (zstandard's error for
# a chunk that does not decompress).
_MCAP_FAILURES = (McapError, struct.error, EOFError, ValueError, KeyError, OSError,
                  MemoryError, zstandard.ZstdError)

# The end of an MCAP file: the footer record (opcode, length, summary_start,
# summary_offset_start, summary_crc) and the closing magic; before the summary section
# (or the footer, without one) the data end record (opcode, length, data_section_crc).
_FOOTER = struct.Struct("<BQQQI")
_DATA_END = struct.Struct("<BQI")
_MAGIC_BYTES = len(MCAP0_MAGIC)
_CRC_BLOCK_BYTES = 1 << 20


class SessionError(ValueError):
    """A file is not a readable session; the message says why and what to do."""


@dataclass(frozen=True)
class Record:
    """A sample or an event with its session time (s) and MCAP log time (ns)."""

    kind: str  # "sample" or "event"
    time_s: float
    log_time_ns: int
    data: dict[str, Any]


def _twin_only(value: Any) -> np.ndarray | None:
    """A value only the twin knows: None in a robot's samples."""
    return None if value is None else np.array(value, dtype=float)


def sample_from_dict(d: dict[str, Any]) -> Sample:
    """Rebuild a Sample from its dict (the inverse of Sample.to_dict()); a robot's
    sample (no true force, trocar, eye rotation) comes back with None there."""
    force = d["force_mN"]
    master = d["master"]
    return Sample(
        step=d["step"], t_s=d["t_s"], q_mm=np.array(d["q_mm"], dtype=float),
        qdot_cmd_mm_s=np.array(d["qdot_cmd_mm_s"], dtype=float),
        tau_abc_mN=np.array([force["a"], force["b"], force["c"]], dtype=float),
        tau_xyz_mN=np.array([force["x"], force["y"], force["z"]], dtype=float),
        tau_norm_mN=force["norm"], true_force_mN=_twin_only(d["true_force_mN"]),
        theta_rad=np.array(d["theta_rad"], dtype=float),
        theta_rate_rad_s=np.array(d["theta_rate_rad_s"], dtype=float),
        rcm_point_mm=np.array(d["rcm_point_mm"], dtype=float),
        pivot_mm=None if d["pivot_mm"] is None else np.array(d["pivot_mm"], dtype=float),
        trocar_mm=_twin_only(d["trocar_mm"]),
        tip_mm=np.array(d["tip_mm"], dtype=float),
        gimbal_a_mm=np.array(d["gimbal_a_mm"], dtype=float),
        tool_axis=np.array(d["tool_axis"], dtype=float), rcm_error_mm=d["rcm_error_mm"],
        eye_rotation=_twin_only(d["eye_rotation"]),
        master=master_command(master), strategy=d["strategy"], module=d["module"],
        learning=d["learning"], kappa_norm=d["kappa_norm"],
        at_limit=np.array(d["at_limit"], dtype=bool),
    )


def master_command(master: dict[str, Any]) -> OperatorCommand:
    """OperatorCommand from a sample's or event's master dict."""
    return OperatorCommand(np.array([float(master["theta1_rad_s"]),
                                     float(master["theta2_rad_s"])]),
                           float(master["insertion_mm_s"]))


def _decode_metadata(path: Path, name: str, values: dict[str, str]) -> dict[str, Any]:
    try:
        return {key: json.loads(value) for key, value in values.items()}
    except json.JSONDecodeError as exc:
        raise SessionError(f"{path}: metadata record {name!r} is not JSON: {exc}") from exc


class SessionReader:
    """An open session file. Use as a context manager, or call close()."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise SessionError(f"{self.path}: no such session file")
        self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise

    def _open(self) -> None:
        path = self.path
        try:
            self._reader = SeekingReader(self._file)
        except _MCAP_FAILURES as exc:
            raise SessionError(f"{path}: not an MCAP file") from exc
        try:
            summary = self._reader.get_summary()
        except _MCAP_FAILURES as exc:
            raise SessionError(
                f"{path}: the file ends early (no MCAP footer or index; the recorder was "
                f"probably stopped before closing it). Run `rcm-console sessions recover "
                f"{path}` to salvage it.") from exc
        if summary is None or summary.statistics is None or (
                summary.statistics.message_count and not summary.chunk_indexes):
            raise SessionError(f"{path}: the file has no index. Run `rcm-console sessions "
                               f"recover {path}` to rebuild it.")
        self.summary = summary
        metadata: dict[str, dict[str, Any]] = {}
        try:
            for record in self._reader.iter_metadata():
                metadata[record.name] = _decode_metadata(path, record.name, record.metadata)
        except _MCAP_FAILURES as exc:
            raise SessionError(f"{path}: unreadable metadata ({exc})") from exc
        if SESSION_METADATA_NAME not in metadata:
            raise SessionError(f"{path}: an MCAP file, but not an rcm-console session "
                               f"(no {SESSION_METADATA_NAME!r} metadata)")
        self.metadata: dict[str, Any] = metadata[SESSION_METADATA_NAME]
        self.session_summary: dict[str, Any] | None = metadata.get(SUMMARY_METADATA_NAME)
        self.extra_metadata = {k: v for k, v in metadata.items()
                               if k not in (SESSION_METADATA_NAME, SUMMARY_METADATA_NAME)}
        stats = summary.statistics
        self.start_ns: int = stats.message_start_time
        self.end_ns: int = stats.message_end_time

    def verify(self) -> None:
        """Check the file's checksums as written: the summary section's CRC, and the data
        section's (one pass over the file, nothing decoded), or where the writer kept
        none (sessions recorded before the data checksum was turned on), each chunk's (the
        chunks decompressed, no message decoded). SessionError naming the damage."""
        path, stream = self.path, self._file
        size = os.fstat(stream.fileno()).st_size
        footer_at = size - _MAGIC_BYTES - _FOOTER.size
        stream.seek(footer_at)
        end = stream.read(_FOOTER.size + _MAGIC_BYTES)
        opcode, _, summary_start, _, summary_crc = _FOOTER.unpack(end[:_FOOTER.size])
        if opcode != Opcode.FOOTER or end[_FOOTER.size:] != MCAP0_MAGIC:
            raise SessionError(f"{path}: damaged (no MCAP footer where it belongs)")
        if summary_crc and summary_crc != self._crc(summary_start or footer_at,
                                                    size - _MAGIC_BYTES - 4):
            raise SessionError(f"{path}: damaged (the index does not match its checksum). "
                               f"Run `rcm-console sessions recover {path}`.")
        data_end_at = (summary_start or footer_at) - _DATA_END.size
        stream.seek(data_end_at)
        opcode, length, data_crc = _DATA_END.unpack(stream.read(_DATA_END.size))
        if opcode != Opcode.DATA_END or length != 4:
            raise SessionError(f"{path}: damaged (no MCAP data end record)")
        if data_crc:
            if data_crc != self._crc(0, data_end_at):
                raise SessionError(f"{path}: damaged (the data do not match their "
                                   f"checksum). Run `rcm-console sessions recover {path}`.")
            return
        try:
            stream.seek(0)
            for _ in SeekingReader(stream, validate_crcs=True).iter_messages():
                pass
        except _MCAP_FAILURES as exc:
            raise SessionError(f"{path}: damaged data ({exc}). Run `rcm-console sessions "
                               f"recover {path}`.") from exc

    def _crc(self, start: int, end: int) -> int:
        """CRC-32 of the file's bytes [start, end)."""
        stream, crc = self._file, 0
        stream.seek(start)
        remaining = end - start
        while remaining > 0:
            block = stream.read(min(remaining, _CRC_BLOCK_BYTES))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            remaining -= len(block)
        return crc

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def channels(self) -> list[dict[str, Any]]:
        """One row per channel: {topic, schema, messages}."""
        counts = self.summary.statistics.channel_message_counts
        rows = []
        for channel_id, channel in sorted(self.summary.channels.items()):
            schema = self.summary.schemas.get(channel.schema_id)
            rows.append({"topic": channel.topic, "schema": schema.name if schema else "",
                         "messages": int(counts.get(channel_id, 0))})
        return rows

    def message_count(self, topic: str) -> int:
        return next((row["messages"] for row in self.channels() if row["topic"] == topic), 0)

    @property
    def duration_s(self) -> float:
        """From the first message to the end of the last sample's step, s."""
        if self.session_summary and "duration_s" in self.session_summary:
            return float(self.session_summary["duration_s"])
        if not self.message_count(SAMPLE_TOPIC):
            return 0.0
        last = self.sample_at(float("inf"))
        end_ns = last.log_time_ns if last else self.end_ns
        return (end_ns - self.start_ns) / 1e9 + float(self.metadata.get("step_s", 0.0))

    def _time_ns(self, time_s: float) -> int:
        return self.start_ns + round(time_s * 1e9)

    def decode(self, channel_topic: str, message: Message) -> Record:
        """A message of `messages` as a Record (SessionError if it is not JSON)."""
        try:
            data = json.loads(message.data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SessionError(f"{self.path}: undecodable message on {channel_topic} at "
                               f"log time {message.log_time}: {exc}") from exc
        kind = "sample" if channel_topic == SAMPLE_TOPIC else "event"
        return Record(kind, (message.log_time - self.start_ns) / 1e9, message.log_time, data)

    def records(self, start_s: float | None = None, end_s: float | None = None,
                topics: tuple[str, ...] = (SAMPLE_TOPIC, EVENT_TOPIC),
                reverse: bool = False) -> Iterator[Record]:
        """Samples and events with start_s <= time < end_s, in recorded order."""
        starting_at = None if start_s is None else max(self.start_ns, self._time_ns(start_s))
        ending_before = None
        if end_s is not None and end_s != float("inf"):
            ending_before = max(self.start_ns, self._time_ns(end_s))
        for topic, message in self.messages(topics, starting_at, ending_before, reverse):
            yield self.decode(topic, message)

    def messages(self, topics: tuple[str, ...] = (SAMPLE_TOPIC, EVENT_TOPIC),
                 starting_at_ns: int | None = None, ending_before_ns: int | None = None,
                 reverse: bool = False) -> Iterator[tuple[str, Message]]:
        """(topic, undecoded message) with starting_at_ns <= log time < ending_before_ns,
        in recorded order; reads only the chunks of that span."""
        try:
            for _, channel, message in self._reader.iter_messages(
                    topics=list(topics), starting_at=starting_at_ns,
                    ending_before=ending_before_ns, reverse=reverse):
                yield channel.topic, message
        except _MCAP_FAILURES as exc:
            raise SessionError(f"{self.path}: damaged data ({exc}). Run `rcm-console "
                               f"sessions recover {self.path}`.") from exc

    def sample_at(self, time_s: float) -> Record | None:
        """The last sample at or before time_s (the first one before the start); reads
        only the chunks around that time."""
        for record in self.records(end_s=None if time_s == float("inf") else time_s + 1e-9,
                                   topics=(SAMPLE_TOPIC,), reverse=True):
            return record
        for record in self.records(topics=(SAMPLE_TOPIC,)):
            return record
        return None


@dataclass
class Session:
    """A whole session in memory.

    samples: dicts equal to Sample.to_dict(), in recorded order; sample_times_s: their
    session times (s, non-decreasing). events: {kind, step, t_s, data} dicts with
    event_times_s. order: ("sample" | "event", index) for every record in recorded order.
    """

    path: Path
    metadata: dict[str, Any]
    summary: dict[str, Any] | None
    channels: list[dict[str, Any]]
    duration_s: float
    samples: list[dict[str, Any]] = field(default_factory=list)
    sample_times_s: list[float] = field(default_factory=list)
    sample_log_times_ns: list[int] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    event_times_s: list[float] = field(default_factory=list)
    order: list[tuple[str, int]] = field(default_factory=list)

    def index_at(self, time_s: float) -> int:
        """Index of the last sample at or before time_s (0 before the first)."""
        if not self.samples:
            raise IndexError("the session has no samples")
        return max(0, bisect.bisect_right(self.sample_times_s, time_s) - 1)

    def sample_at(self, time_s: float) -> dict[str, Any]:
        return self.samples[self.index_at(time_s)]

    def events_between(self, start_s: float, end_s: float) -> list[dict[str, Any]]:
        """Events with start_s <= time < end_s (for a replay crossing them)."""
        lo = bisect.bisect_left(self.event_times_s, start_s)
        hi = bisect.bisect_left(self.event_times_s, end_s)
        return self.events[lo:hi]

    def sample_objects(self) -> list[Sample]:
        return [sample_from_dict(d) for d in self.samples]

    @property
    def event_positions(self) -> list[int]:
        """How many samples were recorded before each event (it applies from there on)."""
        positions, samples = [], 0
        for kind, _ in self.order:
            if kind == "sample":
                samples += 1
            else:
                positions.append(samples)
        return positions


def load_session(path: str | Path) -> Session:
    """Read a whole session; raises SessionError on any problem with the file (a
    checksum that does not match included: `SessionReader.verify`)."""
    with SessionReader(path) as reader:
        reader.verify()
        session = Session(Path(path), reader.metadata, reader.session_summary,
                          reader.channels(), 0.0)
        for record in reader.records():
            if record.kind == "sample":
                session.order.append(("sample", len(session.samples)))
                session.samples.append(record.data)
                session.sample_times_s.append(record.time_s)
                session.sample_log_times_ns.append(record.log_time_ns)
            else:
                session.order.append(("event", len(session.events)))
                session.events.append(record.data)
                session.event_times_s.append(record.time_s)
        session.duration_s = reader.duration_s
    return session
