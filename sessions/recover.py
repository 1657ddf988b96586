"""Salvaging a session file whose writer was killed (`rcm-console sessions recover`).

A recorder killed mid-file leaves every chunk it had flushed intact, then perhaps part
of a chunk, and no summary or index, so MCAP's seeking reader refuses the file. Here
`mcap.stream_reader.StreamReader` reads the file from the start, record by record,
checking each chunk's CRC; everything up to the last complete record (schemas,
channels, metadata, messages of complete chunks, attachments) is written to a new,
indexed file, with a fresh `rcm.session.summary` and an `rcm.recovery` record saying
what was salvaged. The damaged file is never modified; with `in_place` it is kept
beside the new one as NAME.damaged.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from sessions.reader import SessionError
from sessions.recording import DEFAULT_CHUNK_SIZE, SummaryStats, summary_stats
from sessions.schemas import (
    EVENT_TOPIC,
    RECOVERY_METADATA_NAME,
    SAMPLE_TOPIC,
    SESSION_METADATA_NAME,
    SUMMARY_METADATA_NAME,
)


@dataclass
class RecoveryReport:
    """What `recover_session` found and wrote.

    intact: the file had its footer; nothing was written.
    messages: salvaged messages by topic. last_sample_time_s: session time of the last
    salvaged sample. discarded_bytes: bytes after the last complete record.
    stopped_by: why reading stopped early (None when the end was reached cleanly).
    """

    source: Path
    output: Path | None
    intact: bool
    messages: dict[str, int] = field(default_factory=dict)
    samples: int = 0
    last_sample_time_s: float | None = None
    salvaged_bytes: int = 0
    discarded_bytes: int = 0
    stopped_by: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"source": str(self.source),
                "output": None if self.output is None else str(self.output),
                "intact": self.intact, "messages": self.messages, "samples": self.samples,
                "last_sample_time_s": self.last_sample_time_s,
                "salvaged_bytes": self.salvaged_bytes, "discarded_bytes": self.discarded_bytes,
                "stopped_by": self.stopped_by}


def default_output(source: Path) -> Path:
    return source.with_name(f"{source.stem}-recovered{source.suffix or '.mcap'}")


class _Salvage:
    """Copies records into a new MCAP writer, renumbering schemas and channels."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.topics: dict[int, str] = {}
        self.messages: dict[str, int] = {}
        self.stats: SummaryStats | None = None
        self.first_log_ns: int | None = None
        self.last_sample_ns: int | None = None
        self.had_summary_metadata = False

    def add(self, record: Any) -> None:
        if isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = self.writer.register_schema(
                    record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = self.writer.register_channel(
                    record.topic, record.message_encoding,
                    self.schema_ids.get(record.schema_id, 0), dict(record.metadata))
                self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            if record.channel_id not in self.channel_ids:
                return  # a message whose channel record was lost cannot be decoded
            self.writer.add_message(self.channel_ids[record.channel_id], record.log_time,
                                    record.data, record.publish_time, record.sequence)
            topic = self.topics[record.channel_id]
            self.messages[topic] = self.messages.get(topic, 0) + 1
            if self.first_log_ns is None:
                self.first_log_ns = record.log_time
            self._count(topic, record)
        elif isinstance(record, Metadata):
            if record.name == SUMMARY_METADATA_NAME:
                self.had_summary_metadata = True
                return  # rewritten from what was salvaged
            self.writer.add_metadata(record.name, dict(record.metadata))
            if record.name == SESSION_METADATA_NAME:
                with contextlib.suppress(KeyError, ValueError, TypeError):
                    meta = {key: json.loads(record.metadata[key])
                            for key in ("step_s", "scenario_raw")}
                    self.stats = summary_stats(meta)
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name,
                                       record.media_type, record.data)

    def _count(self, topic: str, message: Message) -> None:
        if self.stats is None:
            return
        if topic == SAMPLE_TOPIC:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                self.stats.add_sample(json.loads(message.data), message.log_time)
                self.last_sample_ns = message.log_time
        elif topic == EVENT_TOPIC:
            kind = "?"  # as inspect counts an event without a kind
            with contextlib.suppress(ValueError, AttributeError):
                kind = str(json.loads(message.data).get("kind", "?"))
            self.stats.add_event(kind, message.log_time)


def recover_session(source: str | Path, output: str | Path | None = None, *,
                    in_place: bool = False) -> RecoveryReport:
    """Salvage `source` into `output` (default NAME-recovered.mcap beside it; with
    in_place, into `source` itself, the damaged file kept as NAME.damaged).

    Raises SessionError when the file is missing, not MCAP, or the output exists; an
    intact file is reported as such and nothing is written.
    """
    source = Path(source)
    if not source.is_file():
        raise SessionError(f"{source}: no such file")
    if in_place and output is not None:
        raise SessionError("give either an output file or in_place, not both")
    target = source if in_place else Path(output) if output is not None \
        else default_output(source)
    if not in_place and target.exists():
        raise SessionError(f"{target}: already exists; remove it or choose another output")
    damaged_copy = source.with_name(source.name + ".damaged")
    if in_place and damaged_copy.exists():
        raise SessionError(f"{damaged_copy}: already exists; remove it first")

    temporary = target.with_name(f".{target.name}.recovering")
    try:
        report = _salvage_into(source, temporary)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    if report.intact:
        temporary.unlink(missing_ok=True)
        return report
    if in_place:
        os.replace(source, damaged_copy)
    os.replace(temporary, target)
    report.output = target
    return report


def _salvage_into(source: Path, temporary: Path) -> RecoveryReport:
    report = RecoveryReport(source, None, intact=False)
    try:
        out_file = open(temporary, "wb")  # noqa: SIM115 (closed by the with below)
    except OSError as exc:
        raise SessionError(f"cannot write {temporary.parent}: {exc.strerror}") from exc
    with open(source, "rb") as stream, out_file as out:
        writer = Writer(out, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)
        salvage = _Salvage(writer)
        good_offset = 0
        try:
            reader = StreamReader(stream, validate_crcs=True)
            started = False
            for record in reader.records:
                if not started:
                    writer.start(profile=getattr(record, "profile", ""),
                                 library=getattr(record, "library", "rcm-console recover"))
                    started = True
                if isinstance(record, Footer):
                    report.intact = True
                    break
                salvage.add(record)
                good_offset = stream.tell()
        except InvalidMagic as exc:
            raise SessionError(f"{source}: not an MCAP file") from exc
        except Exception as exc:  # the damaged end of the file, whatever it looks like
            report.stopped_by = f"{type(exc).__name__}: {exc}" if str(exc) else \
                type(exc).__name__
        if not started:
            raise SessionError(f"{source}: not an MCAP file (nothing after the magic)")
        if report.intact:
            return report
        if salvage.stats is not None:
            writer.add_metadata(SUMMARY_METADATA_NAME, salvage.stats.as_metadata(dropped=0))
        size = source.stat().st_size
        report.salvaged_bytes = good_offset
        report.discarded_bytes = size - good_offset
        writer.add_metadata(RECOVERY_METADATA_NAME, {
            "source": json.dumps(source.name), "salvaged_bytes": json.dumps(good_offset),
            "discarded_bytes": json.dumps(size - good_offset),
            "stopped_by": json.dumps(report.stopped_by)})
        writer.finish()
    report.messages = salvage.messages
    report.samples = salvage.messages.get(SAMPLE_TOPIC, 0)
    if salvage.last_sample_ns is not None and salvage.first_log_ns is not None:
        report.last_sample_time_s = (salvage.last_sample_ns - salvage.first_log_ns) / 1e9
    return report
