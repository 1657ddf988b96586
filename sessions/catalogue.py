"""The sessions directory: naming new recordings, listing, inspecting, deleting.

A session's id is its file name without `.mcap`; ids are letters, digits, `.`, `_`
and `-`, start with a letter or digit, and always name a file directly inside the
sessions directory (`session_path` refuses anything else, so no id can reach outside
it). The directory is configurable: `--sessions-dir`, else $RCM_SESSIONS_DIR, else
~/.local/share/rcm-console/sessions (or $XDG_DATA_HOME/rcm-console/sessions).

Listing reads each file's metadata and summary records through MCAP's index (no pass
over the samples, except for a file that lacks the summary record), checks the file's
checksums as inspecting it does (`SessionReader.verify`: a file listed "ok" is one that
inspect reads), and remembers the result per (path, size, modification time). A file
that is not a readable session is listed with status "damaged" and the reason, and
never stops the listing; a symlink that leads out of the directory is not listed.
"""

from __future__ import annotations

import os
import re
import threading
from collections import Counter
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from controller.metrics import first_event_end_s, run_metrics
from controller.scenario import Scenario, ScenarioError, build_scenario
from sessions.reader import SessionError, SessionReader, load_session
from sessions.schemas import SAMPLE_TOPIC

SESSIONS_DIR_ENV = "RCM_SESSIONS_DIR"
SUFFIX = ".mcap"
# A session id: a plain file name without `..` (and not hidden). The API declares it.
SESSION_ID_REGEX = r"^(?!.*\.\.)[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"
_ID_PATTERN = re.compile(SESSION_ID_REGEX)
_LABEL_CHARACTERS = re.compile(r"[^A-Za-z0-9_-]+")


class SessionNotFoundError(LookupError):
    """No session with that id in the sessions directory."""


class InvalidSessionIdError(ValueError):
    """An id that is not a plain session name (for example one with `/` or `..`)."""


class SessionInUseError(RuntimeError):
    """A session being recorded or replayed cannot be deleted now (HTTP 409)."""


def default_sessions_dir() -> Path:
    """$RCM_SESSIONS_DIR, else $XDG_DATA_HOME/rcm-console/sessions, else
    ~/.local/share/rcm-console/sessions."""
    configured = os.environ.get(SESSIONS_DIR_ENV)
    if configured:
        return Path(configured).expanduser()
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home) / "rcm-console" / "sessions"


def new_session_path(sessions_dir: str | Path, label: str | None = None,
                     now: datetime | None = None) -> Path:
    """A fresh file path for a new recording: YYYYMMDD-HHMMSS[-label].mcap (local time),
    with -2, -3... when taken. Creates the directory, and the (empty) file, so that two
    recordings started in the same second cannot get the same path. The label is
    reduced to letters, digits, `_` and `-` (at most 40)."""
    directory = Path(sessions_dir)
    directory.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    clean = _LABEL_CHARACTERS.sub("-", label or "").strip("-")[:40]
    base = f"{stamp}-{clean}" if clean else stamp
    counter = 1
    while True:
        candidate = directory / f"{base}{'' if counter == 1 else f'-{counter}'}{SUFFIX}"
        try:
            candidate.touch(exist_ok=False)
            return candidate
        except FileExistsError:
            counter += 1


def is_valid_id(session_id: str) -> bool:
    """A plain session name: no separators, no `..`, not hidden."""
    return isinstance(session_id, str) and bool(_ID_PATTERN.fullmatch(session_id))


def session_id(path: Path) -> str:
    return path.name[:-len(SUFFIX)] if path.name.endswith(SUFFIX) else path.name


def session_path(sessions_dir: str | Path, session_id: str) -> Path:
    """The file of a session id; InvalidSessionIdError for an id that is not a plain name or
    leads outside the directory, SessionNotFoundError when there is no such file."""
    if not is_valid_id(session_id):
        raise InvalidSessionIdError(f"invalid session id {session_id!r}")
    directory = Path(sessions_dir).resolve()
    path = directory / f"{session_id}{SUFFIX}"
    if not _inside(directory, path):  # a symlink pointing elsewhere
        raise InvalidSessionIdError(f"session {session_id!r} is outside the sessions directory")
    if not path.resolve().is_file():
        raise SessionNotFoundError(f"no session {session_id!r} in {directory}")
    return path


def _inside(directory: Path, path: Path) -> bool:
    """Whether `path` is in `directory` (resolved) once its symlinks are followed."""
    return path.resolve().parent == directory


def _iso_from_mtime(path: Path) -> str:
    return datetime.fromtimestamp(path.stat().st_mtime, UTC).isoformat(timespec="seconds")


def _entry(path: Path) -> dict[str, Any]:
    stat = path.stat()
    entry: dict[str, Any] = {
        "id": session_id(path), "file": path.name, "size_bytes": stat.st_size,
        "created": _iso_from_mtime(path), "duration_s": None, "strategy": None,
        "peak_force_mN": None, "scenario": None, "samples": None, "source": None,
        "label": "", "status": "ok", "error": None,
    }
    try:
        with SessionReader(path) as reader:
            reader.verify()  # as inspect (load_session) does: listed ok, inspected ok
            meta = reader.metadata
            summary = reader.session_summary
            if summary is None:  # an older or foreign file: compute from the samples
                norms = [r.data["force_mN"]["norm"] for r in reader.records(
                    topics=(SAMPLE_TOPIC,))]
                summary = {"peak_force_mN": max(norms, default=0.0), "samples": len(norms)}
            strategies = summary.get("strategies") or [meta.get("strategy")]
            entry.update(
                created=meta.get("created", entry["created"]),
                duration_s=reader.duration_s,
                strategy=meta.get("strategy") if len(strategies) <= 1 else
                "+".join(str(s) for s in strategies),
                peak_force_mN=summary.get("peak_force_mN"),
                samples=summary.get("samples"), scenario=meta.get("scenario"),
                source=meta.get("source"), label=meta.get("label", ""))
    except (SessionError, KeyError, TypeError) as exc:
        entry.update(status="damaged", error=str(exc))
    return entry


class Catalogue:
    """The sessions of one directory, with listing results cached per file version."""

    def __init__(self, sessions_dir: str | Path) -> None:
        self.dir = Path(sessions_dir)
        self._cache: dict[Path, tuple[tuple[int, int], dict[str, Any]]] = {}
        self._lock = threading.Lock()

    def path(self, session_id: str) -> Path:
        return session_path(self.dir, session_id)

    def list(self) -> list[dict[str, Any]]:
        """Every *.mcap file of the directory, newest first (by created)."""
        if not self.dir.is_dir():
            return []
        entries = []
        seen = set()
        directory = self.dir.resolve()
        for path in sorted(self.dir.glob(f"*{SUFFIX}")):
            # As session_path: no symlink out of the directory, only files.
            if not is_valid_id(session_id(path)) or not _inside(directory, path) \
                    or not path.is_file():
                continue
            try:
                stat = path.stat()
            except OSError:
                continue  # deleted while listing
            version = (stat.st_size, stat.st_mtime_ns)
            with self._lock:
                cached = self._cache.get(path)
            if cached is None or cached[0] != version:
                cached = (version, _entry(path))
                with self._lock:
                    self._cache[path] = cached
            seen.add(path)
            entries.append(cached[1])
        with self._lock:
            for stale in set(self._cache) - seen:
                del self._cache[stale]
        return sorted(entries, key=lambda e: (e["created"], e["id"]), reverse=True)

    def inspect(self, session_id: str) -> dict[str, Any]:
        return inspect_session(self.path(session_id))

    def metadata(self, session_id: str) -> dict[str, Any]:
        """A session's metadata (read through the index: cheap). SessionError for a
        file that is not a readable session."""
        with SessionReader(self.path(session_id)) as reader:
            return reader.metadata

    def check_deletable(self, session_id: str, recording: Iterable[Path] = (),
                        replaying: str | None = None) -> Path:
        """The file of a session that may be deleted: SessionInUseError while it is
        among the files `recording` or is the session `replaying`."""
        path = self.path(session_id)
        if path.resolve() in {Path(p).resolve() for p in recording}:
            raise SessionInUseError(f"session {session_id!r} is being recorded; stop the "
                                    "recording first")
        if replaying == session_id:
            raise SessionInUseError(f"session {session_id!r} is being replayed; leave the "
                                    "replay first")
        return path

    def delete(self, session_id: str, recording: Iterable[Path] = (),
               replaying: str | None = None) -> Path:
        """Remove a session's file, unless `check_deletable` refuses (nothing removed)."""
        path = self.check_deletable(session_id, recording, replaying)
        path.unlink()
        with self._lock:
            self._cache.pop(path, None)
        return path


def inspect_session(path: str | Path) -> dict[str, Any]:
    """What a session holds: metadata, duration, channels {topic, schema, messages},
    event counts and the `rcm-console run` metrics of its samples. The recorder writes
    the counts and the metrics in the summary record when it closes the file: they are
    read from there, not from the samples (a file without them, older or recovered, is
    read whole). SessionError on a damaged file."""
    path = Path(path)
    with SessionReader(path) as reader:
        reader.verify()
        meta, summary = reader.metadata, reader.session_summary or {}
        channels, duration_s = reader.channels(), reader.duration_s
    if "metrics" in summary and "event_kinds" in summary:
        samples, events, run = summary["samples"], dict(summary["event_kinds"]), \
            summary["metrics"]
    else:
        session = load_session(path)
        samples = len(session.samples)
        events = dict(Counter(e.get("kind", "?") for e in session.events))
        run = run_metrics(session.sample_objects(),
                          first_event_end_s(_scenario_of(meta, path))) if samples else None
    described = {key: meta.get(key) for key in (
        "scenario", "seed", "strategy", "step_s", "software_version", "created", "source",
        "label", "parent")}
    return {
        "id": session_id(path), "file": str(path), **described,
        "params": meta.get("params"),
        "starts_mid_run": "initial_state" in meta,
        "duration_s": duration_s,
        "samples": samples,
        "dropped": summary.get("dropped"),
        "channels": channels,
        "events": events,
        # As `rcm-console run` prints them (`controller.metrics.summary_metrics`).
        "metrics": None if run is None else {
            "scenario": _scenario_of(meta, path).name, "strategy": meta.get("strategy", ""),
            "seed": meta.get("seed", 0), **run},
    }


def _scenario_of(meta: dict[str, Any], path: Path) -> Scenario:
    try:
        return build_scenario(meta["scenario_raw"])
    except (KeyError, TypeError, ValueError, ScenarioError) as exc:
        raise SessionError(f"{path}: the recorded scenario does not build: {exc}") from exc
