"""`rcm-console serve` as a user runs it: one URL printed, Ctrl-C stops everything,
a busy port or bad input gives one clear line and status 2."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

CONSOLE = str(Path(sys.executable).with_name("rcm-console"))
URL_PATTERN = re.compile(r"open (http://127\.0\.0\.1:\d+/)")


class RunningConsole:
    """A `rcm-console` subprocess and the URL it printed (output goes to files)."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.stdout_path = tmp_path / "console.stdout"
        self.stderr_path = tmp_path / "console.stderr"
        with self.stdout_path.open("w") as out, self.stderr_path.open("w") as err:
            self.process = subprocess.Popen([CONSOLE, *args], stdout=out, stderr=err)
        self.url = self._wait_for_url(60.0)

    def _wait_for_url(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            match = URL_PATTERN.search(self.stdout_path.read_text())
            if match:
                return match.group(1)
            if self.process.poll() is not None:
                break
            time.sleep(0.1)
        self.stop()
        raise AssertionError(f"no URL printed; stderr: {self.stderr_path.read_text()}")

    def get_json(self, path: str) -> dict:
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(self.url + path.lstrip("/"), timeout=10) as response:
            return json.load(response)

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C, as a user would; the exit status."""
        self.process.send_signal(signal.SIGINT)
        return self.process.wait(timeout_s)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def run_console(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CONSOLE, *args], capture_output=True, text=True, timeout=60)


def test_plain_rcm_console_serves_prints_one_url_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    console = RunningConsole(tmp_path, "--port", "0", "--period", "0.02")
    try:
        lines = console.stdout_path.read_text().splitlines()
        assert len(lines) == 1 and lines[0].count("http://") == 1
        health = console.get_json("/api/health")
        assert health["loop_running"] is True
        assert console.get_json("/api/info")["period_s"] == 0.02
        assert console.get_json("/api/state")["estop"] is False
        status = console.interrupt()
    finally:
        console.stop()
    assert status == 0
    assert console.stdout_path.read_text().splitlines()[-1] == "rcm-console: stopped"
    assert "Traceback" not in console.stderr_path.read_text()


def test_sigterm_stops_it_cleanly_too(tmp_path: Path) -> None:
    console = RunningConsole(tmp_path, "serve", "--port", "0")
    try:
        console.process.terminate()
        status = console.process.wait(20)
    finally:
        console.stop()
    assert status == 0
    assert console.stdout_path.read_text().splitlines()[-1] == "rcm-console: stopped"


def test_a_busy_port_gives_a_clear_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = run_console("serve", "--port", str(port))
    assert result.returncode == 2
    assert f"port {port} on 127.0.0.1 is already in use" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("args", "words"), [
    (["--period", "5"], "--period"),
    (["--spin", "-0.001"], "--spin"),
    (["--loop-cpu", "999"], "--loop-cpu"),
    (["--scenario", "no-such-scenario"], "unknown scenario"),
    (["--set", "beta_mN=-4"], "beta_mN"),
    (["--port", "70000"], "--port"),
    (["--strategy", "magic"], "invalid choice"),
])
def test_bad_input_exits_2_with_one_line(args: list[str], words: str) -> None:
    result = run_console("serve", *args)
    assert result.returncode == 2
    assert words in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
