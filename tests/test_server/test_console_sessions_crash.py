"""A console killed with SIGKILL while recording: the file is recovered with
`rcm-console sessions recover`, and the next console lists and replays it."""

from __future__ import annotations

import json
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from support.cli import CONSOLE, RunningConsole

from server.web.guard import CHANGE_HEADERS

# The loop period of the console under test (s): samples per second = 1 / PERIOD_S.
PERIOD_S = 0.01


# Each test starts `rcm-console` processes of its own: seconds apiece.
pytestmark = pytest.mark.slow


def request(url: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url + path.lstrip("/"), data=data,
                                 method="GET" if body is None else "POST",
                                 headers={"Content-Type": "application/json", **CHANGE_HEADERS})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(req, timeout=20) as response:
        return json.load(response)


def sessions_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CONSOLE, "sessions", *args], capture_output=True, text=True,
                          timeout=120)


def test_sigkill_while_recording_loses_at_most_about_a_second(tmp_path: Path) -> None:
    sessions_dir = tmp_path / "sessions"
    console = RunningConsole(tmp_path, "serve", "--port", "0", "--period", str(PERIOD_S),
                             "--sessions-dir", str(sessions_dir))
    try:
        started = request(console.url, "/api/recording/start", {"label": "killed"})
        request(console.url, "/api/master", {"theta1_rad_s": 0.04, "insertion_mm_s": 0.1})
        deadline = time.monotonic() + 30
        while (state := request(console.url, "/api/recording"))["samples"] < 250:
            assert time.monotonic() < deadline, state
            time.sleep(0.1)
        written = state["samples"]
        console.process.kill()  # SIGKILL: no chance to close the file
        console.process.wait(10)
    finally:
        console.stop()

    killed = sessions_dir / started["file"]
    inspect = sessions_cli("inspect", str(killed))
    assert inspect.returncode != 0 and "recover" in inspect.stderr + inspect.stdout
    recovered_run = sessions_cli("recover", str(killed))
    assert recovered_run.returncode == 0, recovered_run.stderr
    recovered = killed.with_name(killed.stem + "-recovered.mcap")
    assert recovered.is_file()
    report = sessions_cli("inspect", str(recovered), "--json")
    assert report.returncode == 0, report.stderr
    inspected = json.loads(report.stdout)
    rows = {row["topic"]: row for row in inspected["channels"]}
    assert rows["/tf"]["schema"] == "foxglove.FrameTransform"
    assert rows["/scene"]["schema"] == "foxglove.SceneUpdate"
    kept = rows["/rcm/sample"]["messages"]
    # The recorder flushes every 0.5 s: what it had written when last asked, less at
    # most about one second of samples, survives the kill.
    assert kept >= written - 1.0 / PERIOD_S, (kept, written)
    print(f"\nSIGKILL: {kept} samples kept of {written} written when last asked")

    # The next console lists both files (the killed one as damaged) and replays the
    # recovered one.
    again = RunningConsole(tmp_path, "serve", "--port", "0", "--sessions-dir",
                           str(sessions_dir))
    try:
        listed = {e["id"]: e for e in request(again.url, "/api/sessions")["sessions"]}
        assert listed[killed.stem]["status"] == "damaged"
        assert "recover" in listed[killed.stem]["error"]
        assert listed[recovered.stem]["status"] == "ok"
        replay = request(again.url, "/api/replay/start", {"session": recovered.stem})
        assert replay["active"] and replay["samples"] == kept
        seeked = request(again.url, "/api/replay/seek", {
            "timeline_s": (replay["timeline_start_s"] + replay["timeline_end_s"]) / 2})
        assert 0 < seeked["index"] < kept - 1
    finally:
        again.stop()
