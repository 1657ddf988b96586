"""`rcm-console serve` as a user runs it: one URL printed, Ctrl-C stops everything,
a busy port or bad input gives one clear line and status 2."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from support.cli import RunningConsole, run_console

# Each test starts `rcm-console` processes of its own: seconds apiece.
pytestmark = pytest.mark.slow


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
