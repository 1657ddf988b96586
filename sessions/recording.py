"""Recording sessions to MCAP: headless runs (`record_run`) and the live loop (`Recorder`).

A session file (`SessionWriter`) holds a metadata record `rcm.session`, chunks of
messages on the channels of sessions.schemas, then at close a metadata record
`rcm.session.summary` and MCAP's summary section with the indexes. Each message's
log_time is ns since the Unix epoch, later than the one before; session time is
log_time minus the first message's. The live recorder flushes every `flush_period_s`
(0.5 s); `rcm-console sessions recover` (sessions.recover) rebuilds a file that a crash
left without its summary. Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import os
import threading
import time
from array import array
from collections import deque
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from controller.events import EventKind
from controller.metrics import column_metrics, first_event_end_s, recovery_threshold_mN
from controller.params import ControllerParams
from controller.sample_buffer import SampleBuffer
from controller.scenario import Scenario, build_scenario
from controller.simulation import Sample, Simulation
from sessions.foxglove_scene import SceneGeometry
from sessions.schemas import (
    CHANNELS,
    EVENT_TOPIC,
    SAMPLE_TOPIC,
    SCENE_TOPIC,
    SESSION_METADATA_NAME,
    SUMMARY_METADATA_NAME,
    TF_TOPIC,
)
from sessions.snapshot import capture_state

# Metadata every session carries (see session_metadata()).
REQUIRED_METADATA = ("scenario", "scenario_raw", "seed", "strategy", "params", "step_s",
                     "software_version")

# 3D channels are written at most this often (session time); samples always.
DEFAULT_SCENE_PERIOD_S = 1.0 / 30.0
# Smaller chunks seek faster when scrubbing a replay; 256 KiB holds about 100 samples.
DEFAULT_CHUNK_SIZE = 256 * 1024


class RecordingError(RuntimeError):
    """A recording could not be started or written; the message names the file."""


def software_version() -> str:
    try:
        return importlib.metadata.version("rcm-console")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def session_metadata(scenario: Scenario, params: ControllerParams, seed: int, *,
                     source: str = "console", label: str = "",
                     initial_state: dict[str, Any] | None = None,
                     **extra: Any) -> dict[str, Any]:
    """The metadata of a session (what `Recorder` and `record_run` write).

    params: the controller parameters in force at the first recorded step.
    source: "run" (headless), "console" (live) or "resim" (a re-simulation).
    initial_state: a `sessions.snapshot.capture_state(sim)` taken just before the first
        recorded step, when the recording does not start at the scenario's initial state.
    extra: further JSON-ready values (for example parent=... for a re-simulation).
    """
    metadata = {
        "scenario": scenario.name, "scenario_raw": scenario.raw, "seed": int(seed),
        "strategy": params.strategy, "params": params.to_dict(),
        "step_s": scenario.step_s, "software_version": software_version(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "source": source, "label": label, **extra,
    }
    if initial_state is not None:
        metadata["initial_state"] = initial_state
    return metadata


def _check_metadata(metadata: dict[str, Any]) -> dict[str, str]:
    """Validate and encode metadata as MCAP wants it: every value a JSON string."""
    if not isinstance(metadata, dict):
        raise RecordingError(f"session metadata must be a dict, got {type(metadata).__name__}")
    missing = [key for key in REQUIRED_METADATA if key not in metadata]
    if missing:
        raise RecordingError(f"session metadata lacks {', '.join(missing)}")
    metadata = {"created": datetime.now(UTC).isoformat(timespec="seconds"), **metadata}
    try:
        ControllerParams(**metadata["params"])
        build_scenario(metadata["scenario_raw"])
        return {key: json.dumps(value, allow_nan=False) for key, value in metadata.items()}
    except (TypeError, ValueError, KeyError) as exc:
        raise RecordingError(f"invalid session metadata: {exc}") from exc


def summary_stats(metadata: dict[str, Any]) -> SummaryStats:
    """The running totals for a session of this metadata (its step, its scenario's first
    eye rotation and recovery threshold, as `summary_metrics` takes them)."""
    scenario = build_scenario(metadata["scenario_raw"])
    return SummaryStats(float(metadata["step_s"]), first_event_end_s(scenario),
                        recovery_threshold_mN(scenario))


class SummaryStats:
    """Running totals for the `rcm.session.summary` record, and the columns the run's
    metrics (`controller.metrics.column_metrics`) are computed from at the close, so
    that inspecting a session reads them instead of its samples (8 bytes a value: about
    10 MB for 200,000 samples)."""

    def __init__(self, step_s: float, after_s: float | None = None,
                 recover_below_mN: float | None = None) -> None:
        self.step_s = step_s
        self.after_s = after_s
        self.recover_below_mN = recover_below_mN
        self.samples = 0
        self.events = 0
        self.event_kinds: dict[str, int] = {}
        self.force_sum_mN = 0.0
        self.peak_force_mN = 0.0
        self.first_log_ns: int | None = None
        self.first_sample_ns: int | None = None
        self.last_sample_ns: int | None = None
        self.strategies: list[str] = []
        self._force_mN = array("d")
        self._theta_rad = array("d")  # theta1, theta2 of each sample
        self._t_s = array("d")
        self._rcm_error_mm = array("d")  # the known ones (a robot's samples have none)
        self._counts = {"learning_steps": 0, "robot_caused_steps": 0,
                        "human_caused_steps": 0, "rcm_shift_steps": 0}

    def add_sample(self, sample: dict[str, Any], log_time_ns: int) -> None:
        """Count a sample dict (KeyError, TypeError or ValueError, and nothing counted,
        for one that lacks a value)."""
        norm = float(sample["force_mN"]["norm"])
        theta1, theta2 = (float(v) for v in sample["theta_rad"])
        t_s, error, module = float(sample["t_s"]), sample["rcm_error_mm"], sample["module"]
        learning, strategy = bool(sample["learning"]), sample["strategy"]
        if error is not None:
            self._rcm_error_mm.append(float(error))
        self.samples += 1
        self.force_sum_mN += norm
        self.peak_force_mN = max(self.peak_force_mN, norm)
        if strategy not in self.strategies:
            self.strategies.append(strategy)
        self._force_mN.append(norm)
        self._theta_rad.extend((theta1, theta2))
        self._t_s.append(t_s)
        self._counts["learning_steps"] += learning
        self._counts["robot_caused_steps"] += module == "robot-caused"
        self._counts["human_caused_steps"] += module == "human-caused"
        self._counts["rcm_shift_steps"] += module == "rcm-shift"
        self._seen(log_time_ns)
        if self.first_sample_ns is None:
            self.first_sample_ns = log_time_ns
        self.last_sample_ns = log_time_ns

    def add_event(self, kind: str, log_time_ns: int) -> None:
        self.events += 1
        self.event_kinds[kind] = self.event_kinds.get(kind, 0) + 1
        self._seen(log_time_ns)

    def _seen(self, log_time_ns: int) -> None:
        if self.first_log_ns is None:
            self.first_log_ns = log_time_ns

    @property
    def duration_s(self) -> float:
        """From the first message to the end of the last sample's step, s."""
        if self.last_sample_ns is None or self.first_log_ns is None:
            return 0.0
        return (self.last_sample_ns - self.first_log_ns) / 1e9 + self.step_s

    def metrics(self) -> dict[str, Any] | None:
        """The run's metrics (`controller.metrics.run_metrics` of the samples written),
        None without samples."""
        if not self.samples:
            return None
        return column_metrics(np.frombuffer(self._force_mN),
                              np.frombuffer(self._theta_rad).reshape(-1, 2),
                              np.frombuffer(self._t_s), np.frombuffer(self._rcm_error_mm),
                              dict(self._counts), self.after_s, self.recover_below_mN)

    def as_metadata(self, dropped: int) -> dict[str, str]:
        values = {
            "duration_s": self.duration_s, "samples": self.samples, "events": self.events,
            "event_kinds": self.event_kinds, "peak_force_mN": self.peak_force_mN,
            "mean_force_mN": self.force_sum_mN / self.samples if self.samples else 0.0,
            "strategies": self.strategies, "dropped": dropped, "metrics": self.metrics(),
        }
        return {key: json.dumps(value) for key, value in values.items()}


class SessionWriter:
    """Writes one session file, synchronously (the caller owns the thread).

    `write_sample` / `write_event` take JSON-ready dicts and a log time (ns); `flush`
    closes the open chunk and pushes it to the OS; `finish` writes the summary and
    closes the file. Not thread-safe.
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any], *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 scene_period_s: float = DEFAULT_SCENE_PERIOD_S) -> None:
        self.path = Path(path)
        encoded = _check_metadata(metadata)
        params = metadata["params"]
        self.geometry = SceneGeometry(metadata["scenario_raw"], float(params["beta_mN"]),
                                      float(params["c_mN"]))
        self.stats = summary_stats(metadata)
        self.scene_period_ns = int(scene_period_s * 1e9)
        self._last_scene_ns: int | None = None
        self._last_log_ns = 0
        self._sequence = 0
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in finish)
        except OSError as exc:
            raise RecordingError(f"cannot record to {self.path}: {exc.strerror}") from exc
        stat = os.fstat(self._file.fileno())
        self._identity = (stat.st_dev, stat.st_ino)
        # The data section's checksum too, so that a reader can verify the whole file
        # in one pass (sessions.reader.SessionReader.verify).
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library=f"rcm-console/{software_version()}")
        self._channels: dict[str, int] = {}
        for spec in CHANNELS:
            schema_id = self._writer.register_schema(spec.schema_name, "jsonschema",
                                                     spec.schema_text.encode())
            self._channels[spec.topic] = self._writer.register_channel(spec.topic, "json",
                                                                       schema_id)
        self._writer.add_metadata(SESSION_METADATA_NAME, encoded)
        self._writer.flush()
        self.finished = False

    def _next_time(self, log_time_ns: int) -> int:
        log_time_ns = max(int(log_time_ns), self._last_log_ns + 1)
        self._last_log_ns = log_time_ns
        return log_time_ns

    def _add(self, topic: str, message: dict[str, Any], log_time_ns: int) -> None:
        self._sequence = (self._sequence + 1) % 2**32
        self._writer.add_message(self._channels[topic], log_time=log_time_ns,
                                 data=json.dumps(message).encode(), publish_time=log_time_ns,
                                 sequence=self._sequence)

    def write_sample(self, sample: dict[str, Any], log_time_ns: int) -> int:
        """Write a sample dict (Sample.to_dict()); returns the log time used."""
        log_time_ns = self._next_time(log_time_ns)
        self._add(SAMPLE_TOPIC, sample, log_time_ns)
        self.stats.add_sample(sample, log_time_ns)
        if self._last_scene_ns is None or \
                log_time_ns - self._last_scene_ns >= self.scene_period_ns:
            self._last_scene_ns = log_time_ns
            for transform in self.geometry.transforms(sample, log_time_ns):
                self._add(TF_TOPIC, transform, log_time_ns)
            self._add(SCENE_TOPIC, self.geometry.scene(sample, log_time_ns), log_time_ns)
        return log_time_ns

    def write_event(self, event: dict[str, Any], log_time_ns: int) -> int:
        """Write an event dict {kind, step, t_s, data}; returns the log time used."""
        log_time_ns = self._next_time(log_time_ns)
        self._add(EVENT_TOPIC, event, log_time_ns)
        self.stats.add_event(str(event["kind"]), log_time_ns)
        if event["kind"] == EventKind.PARAMS:  # the arrow's colour follows beta and c
            after = (event.get("data") or {}).get("params") or {}
            self.geometry.beta_mN = float(after.get("beta_mN", self.geometry.beta_mN))
            self.geometry.c_mN = float(after.get("c_mN", self.geometry.c_mN))
        return log_time_ns

    def flush(self) -> None:
        """Close the open chunk and hand the file to the OS; RecordingError if the file
        is no longer at its path (see `check_in_place`)."""
        self._writer.flush()
        self.check_in_place()

    def check_in_place(self) -> None:
        """RecordingError if the file being written is no longer at its path: deleted,
        moved or replaced, what is written goes nowhere a reader will look."""
        try:
            stat = os.stat(self.path)
        except OSError:
            stat = None
        if stat is None or (stat.st_dev, stat.st_ino) != self._identity:
            raise RecordingError("the file was deleted or replaced while it was being "
                                 "recorded; the recording is lost")

    def finish(self, dropped: int = 0) -> None:
        """Write the summary and the index and close the file; RecordingError if the file
        is no longer at its path."""
        if self.finished:
            return
        self.finished = True
        try:
            self._writer.add_metadata(SUMMARY_METADATA_NAME, self.stats.as_metadata(dropped))
            self._writer.finish()
            self.check_in_place()
        finally:
            self._file.close()

    def abandon(self) -> None:
        """Close the file without a summary (after a write error)."""
        self.finished = True
        with contextlib.suppress(OSError):
            self._file.close()


def make_event(kind: str, step: int, t_s: float, data: dict[str, Any] | None) -> dict[str, Any]:
    """Validate an event; raises ValueError naming the problem."""
    try:
        kind = EventKind(kind).value
    except ValueError:
        raise ValueError(f"unknown event kind {kind!r}; choose one of "
                         f"{', '.join(EventKind)}") from None
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 0:
        raise ValueError(f"event step must be a non-negative integer, got {step!r}")
    if not isinstance(t_s, int | float) or not math.isfinite(t_s):
        raise ValueError(f"event t_s must be a finite number, got {t_s!r}")
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ValueError(f"event data must be a dict, got {type(data).__name__}")
    event = {"kind": kind, "step": int(step), "t_s": float(t_s), "data": data}
    try:
        json.dumps(event, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"event data must be JSON-ready: {exc}") from exc
    return event


def _sample_dict(sample: Sample | dict[str, Any]) -> dict[str, Any]:
    return sample if isinstance(sample, dict) else sample.to_dict()


def record_run(path: str | Path, scenario: Scenario, strategy: str, seed: int,
               samples: list[Sample]) -> None:
    """Record a finished headless run (`rcm-console run --record FILE.mcap`).

    The scenario's own eye rotations are written as events marked "scripted" (for the
    channel and the timeline; re-simulation takes them from the scenario).
    """
    params = scenario.controller.updated(strategy=strategy)
    writer = SessionWriter(path, session_metadata(scenario, params, seed, source="run"))
    start_ns = time.time_ns()
    pending = sorted(scenario.events, key=lambda e: e.start_s)
    try:
        for sample in samples:
            # An event that starts within this step is in effect from this sample on.
            while pending and pending[0].start_s < sample.t_s + scenario.step_s - 1e-12:
                event = pending.pop(0)
                writer.write_event(make_event("eye-rotation", sample.step, event.start_s, {
                    "angle_rad": event.angle_rad, "axis": list(event.axis),
                    "duration_s": event.duration_s, "scripted": True,
                }), start_ns + round(max(event.start_s, sample.t_s) * 1e9))
            writer.write_sample(sample.to_dict(), start_ns + round(sample.t_s * 1e9))
        writer.finish()
    except BaseException:
        writer.abandon()
        raise


def start_recording(sim: Simulation, path: str | Path, *, label: str = "",
                    **recorder_options: Any) -> Recorder:
    """A Recorder for a live twin, with its metadata and a snapshot of its state.

    Call it between two steps of `sim` and connect the recorder before the next, so
    that it sees every step from the snapshot on (a headless driver of a Simulation can
    do that directly). The console's loop, in its own thread or process, goes through
    `sessions.live.LiveRecording` instead, which uses the loop's `attach`.
    """

    metadata = session_metadata(sim.scenario, sim.params, sim.seed, source="console",
                                label=label, initial_state=capture_state(sim))
    return Recorder(path, metadata, **recorder_options)


class Recorder:
    """Records the live loop to `path` without ever blocking it.

    `sample(sample)` and `event(kind, step, t_s, data)` only stamp the wall clock and
    queue; a writer thread of the recorder's own serialises and writes, and closes a
    chunk at least every `flush_period_s`. Samples beyond `queue_size` waiting for the
    writer are dropped oldest first and counted in `dropped`; events are never dropped.
    Hand over a `Sample` (or its dict) and do not modify it afterwards.

    The metadata (see `session_metadata`) must describe the twin as it is just before
    the first sample handed over: parameters in force, and `initial_state` when that is
    not the scenario's initial state. Call the methods from the loop thread in step
    order: an event with step k is one that took effect before the sample of step k.
    After `close()`, further samples and events are ignored.
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any], *,
                 queue_size: int = 10_000, flush_period_s: float = 0.5,
                 scene_period_s: float = DEFAULT_SCENE_PERIOD_S) -> None:
        if not flush_period_s > 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        self.path = Path(path)
        self._samples: SampleBuffer[Any] = SampleBuffer("recorder", queue_size)
        self._events: deque[tuple[int, int, dict[str, Any]]] = deque()
        self._order_lock = threading.Lock()
        self._order = 0
        self._flush_period_s = flush_period_s
        self._writer = SessionWriter(path, metadata, scene_period_s=scene_period_s)
        self._stop = threading.Event()
        self._closed = False
        self.written = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.path.name}",
                                        daemon=True)
        self._thread.start()

    @property
    def dropped(self) -> int:
        """Samples dropped because the writer fell behind (or failed)."""
        return self._samples.dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def _next_order(self) -> int:
        with self._order_lock:
            self._order += 1
            return self._order

    def sample(self, sample: Sample | dict[str, Any], log_time_ns: int | None = None) -> None:
        """Queue one loop sample (never blocks). log_time_ns: when it happened (ns since
        the epoch), for a sample held back before the recorder existed; default now."""
        if self._closed:
            return
        self._samples.sample((self._next_order(),
                           time.time_ns() if log_time_ns is None else int(log_time_ns), sample))

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any] | None = None,
              log_time_ns: int | None = None) -> None:
        """Queue an event (kinds: controller.events EventKind; raises ValueError on a
        bad kind or data, before anything is queued). log_time_ns: as for `sample`."""
        event = make_event(kind, step, t_s, data)
        if self._closed:
            return
        self._events.append((self._next_order(),
                             time.time_ns() if log_time_ns is None else int(log_time_ns), event))

    def _take(self) -> list[tuple[int, int, str, Any]]:
        items = [(order, t, "sample", s) for order, t, s in self._samples.drain()]
        while self._events:
            order, t, event = self._events.popleft()
            items.append((order, t, "event", event))
        items.sort(key=lambda item: item[0])
        return items

    def _run(self) -> None:
        last_flush = time.monotonic()
        poll_s = min(0.1, self._flush_period_s / 5)
        while True:
            stopping = self._stop.wait(poll_s)
            for _, log_time_ns, kind, payload in self._take():
                if self.error is not None:
                    if kind == "sample":
                        self._samples.count_dropped()
                    continue
                try:
                    if kind == "sample":
                        self._writer.write_sample(_sample_dict(payload), log_time_ns)
                        self.written += 1
                    else:
                        self._writer.write_event(payload, log_time_ns)
                except Exception as exc:  # disk full, unwritable value: stop writing
                    self.error = exc
            if self.error is None and (stopping or
                                       time.monotonic() - last_flush >= self._flush_period_s):
                try:
                    self._writer.flush()
                except Exception as exc:
                    self.error = exc
                last_flush = time.monotonic()
            if stopping:
                break

    def close(self) -> None:
        """Write what is queued, the summary and the index; raises RecordingError if
        writing failed at any point (the file then needs `sessions recover`)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join()
        if self.error is None:
            try:
                self._writer.finish(dropped=self.dropped)
            except Exception as exc:
                self.error = exc
        if self.error is not None:
            self._writer.abandon()
            raise RecordingError(f"recording to {self.path} failed: {self.error}")

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
