"""The robot path on a busy machine: `serve --robot` against `fake-robot` at the default
10 ms period, both as real processes, while headless Chromium renders the console on the
same machine. A run without faults trips nothing; a pulled cable at its end still trips
within the stale bound. RCM_SOAK_S sets the fault-free time (default 20 s; the issue's
check is 600 s: `RCM_SOAK_S=600 bash tests/run.sh -k soak`)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Any

import httpx
import playwright.sync_api as playwright_sync
import pytest
from support.browser import BROWSER_TESTS, CHROMIUM, CHROMIUM_ARGS, VIEWPORT
from support.console import console_http
from support.robot_cli import free_port, rcm, state, stop, wait_for

pytestmark = [*BROWSER_TESTS, pytest.mark.slow]

SOAK_S = float(os.environ.get("RCM_SOAK_S", "20"))
# The master swings theta1 back and forth so that the tool keeps moving all along.
SWING_S = 4.0


def command(http: httpx.Client, sense: float) -> None:
    response = http.post("/api/master", json={"theta1_rad_s": 0.05 * sense,
                                              "insertion_mm_s": 0.05 * sense})
    assert response.status_code == 200, (response.text, state(http)["safety"])


def soak(http: httpx.Client, seconds: float) -> dict[str, Any]:
    """Drive for `seconds`; every trip seen, and the worst stale age reported."""
    started = time.monotonic()
    sense, swung = 1.0, started
    while time.monotonic() - started < seconds:
        now = state(http)
        if now["safety"]["tripped"]:
            return now
        if time.monotonic() - swung > SWING_S:
            sense, swung = -sense, time.monotonic()
            command(http, sense)
        time.sleep(0.5)
    return state(http)


def test_no_spurious_trip_while_a_browser_renders_and_a_silent_robot_still_trips(
        tmp_path: Path) -> None:
    robot_port, web_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    log = (tmp_path / "processes.log").open("w")
    # The cable is pulled SOAK_S after motion starts.
    robot = rcm("fake-robot", "--port", str(robot_port), "--fault", f"silent@{SOAK_S:g}",
                out=log)
    server = rcm("serve", "--robot", f"udp://127.0.0.1:{robot_port}", "--port",
                 str(web_port), "--sessions-dir", str(tmp_path / "sessions"), out=log)
    url = f"http://127.0.0.1:{web_port}/"
    http = console_http(url, timeout_s=10)
    try:
        wait_for(lambda: http.get("/api/health").status_code == 200, "the server", 60)
        with playwright_sync.sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(url)
                wait_for(lambda: http.get("/api/health").json()["viser_clients"] >= 1,
                         "the page's 3D scene", 90)
                wait_for(lambda: state(http)["safety"]["plant"]["connected"],
                         "the robot's first state")
                wait_for(lambda: http.post("/api/estop/reset").status_code == 200 and
                         state(http)["safety"]["motion_enabled"], "the reset")
                command(http, 1.0)
                moved_at = time.monotonic()
                after = soak(http, SOAK_S - 1.0)
                assert not after["safety"]["tripped"], (
                    f"tripped {time.monotonic() - moved_at:.1f} s into a fault-free run:",
                    after["safety"]["trips"])
                assert page.evaluate("window.rcmConsole.messages") > 10 * SOAK_S  # rendering
                assert any(after["qdot_cmd_mm_s"])  # still moving
                tripped = wait_for(lambda: state(http)["safety"]["tripped"],
                                   "the silent robot's trip", 10)
                assert set(tripped) & {"stale-sensor", "disconnected"}
                now = state(http)
                stale = [t for t in now["safety"]["trips"] if t["reason"] == "stale-sensor"]
                assert stale, now["safety"]["trips"]
                limits = now["safety"]["limits"]
                # Latched at the bound: the reading max_stale_s old, and not much more.
                assert limits["max_stale_s"] <= stale[0]["values"]["age_s"] <= \
                    limits["max_stale_s"] + 0.1
                assert not any(now["qdot_cmd_mm_s"])
            finally:
                browser.close()
    finally:
        http.close()
        stop(server)
        stop(robot)
        log.close()
        out = (tmp_path / "processes.log").read_text()
        assert "Traceback" not in out, out
