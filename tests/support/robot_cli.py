"""`rcm-console serve --robot` and `fake-robot` as real processes, for the robot CLI
tests: the link key, free ports, starting and stopping, polling the console's state."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from typing import IO, Any

import httpx

KEY = "the robot CLI tests' link key"  # both sides get it as RCM_ROBOT_KEY
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RCM_ROBOT_KEY": KEY}


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def rcm(*args: str, out: IO[str] | None = None) -> subprocess.Popen[str]:
    """`rcm-console ARGS`; its output is read at `stop`, or goes to `out` (a long run
    would fill a pipe nobody reads)."""
    return subprocess.Popen([sys.executable, "-m", "server.cli", *args],
                            stdout=out or subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=ENV)


def stop(process: subprocess.Popen[str]) -> str:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:
            process.kill()
    out, _ = process.communicate()
    return out or ""


def wait_for(condition: Callable[[], Any], what: str, timeout_s: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = condition()
        except httpx.HTTPError:
            value = None
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def state(http: httpx.Client) -> dict[str, Any]:
    response = http.get("/api/state")
    assert response.status_code == 200, response.text
    return response.json()
