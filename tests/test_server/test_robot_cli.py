"""The issue's "done when", with real processes: `rcm-console serve --robot` against
`rcm-console fake-robot`. Killing the robot mid-motion stops commanded motion and shows
the trip in /api/state while the server keeps serving; restarting it and resetting
resumes; a force above the hard limit stops motion. (The bounds in periods are counted
exactly in tests/test_server/test_robot_faults.py; here the clocks are real.)"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx
import pytest
import websockets.sync.client as ws_client
from support.console import console_http
from support.robot_cli import ENV, KEY, free_port, rcm, state, stop, wait_for

from controller.scenario import load_scenario
from server.robot.key import RobotKeyError, key_from_options
from server.robot.network_plant import RobotLink
from server.runtime.loop import LoopSpec

# Each test starts `rcm-console` processes of its own: seconds apiece.
pytestmark = pytest.mark.slow


PERIOD_S = 0.02  # both sides; a little slack for a loaded test machine


class Robot:
    def __init__(self, transport: str, port: int, *faults: str) -> None:
        self.process = rcm("fake-robot", "--port", str(port), "--transport", transport,
                           "--period", str(PERIOD_S), *[f"--fault={f}" for f in faults])
        line = self.process.stdout.readline()  # type: ignore[union-attr]
        assert "fake-robot:" in line and f"{transport}://127.0.0.1:{port}" in line, line

    def kill(self) -> None:
        if self.process.returncode is not None:
            return
        self.process.kill()  # SIGKILL: the robot is gone, no goodbye
        self.process.communicate(timeout=10)


@pytest.fixture(params=["udp", "tcp"])
def setup(request: pytest.FixtureRequest) -> Iterator[tuple[str, int, httpx.Client]]:
    transport = request.param
    robot_port = free_port(socket.SOCK_DGRAM if transport == "udp" else socket.SOCK_STREAM)
    web_port = free_port(socket.SOCK_STREAM)
    server = rcm("serve", "--robot", f"{transport}://127.0.0.1:{robot_port}", "--port",
                 str(web_port), "--period", str(PERIOD_S))
    http = console_http(f"http://127.0.0.1:{web_port}", timeout_s=10)
    try:
        wait_for(lambda: http.get("/api/health").status_code == 200, "the server")
        yield transport, robot_port, http
    finally:
        http.close()
        out = stop(server)
        assert "Traceback" not in out and KEY not in out, out


def moving(http: httpx.Client) -> bool:
    return any(v != 0.0 for v in state(http)["qdot_cmd_mm_s"])


def connect_and_move(http: httpx.Client) -> None:
    wait_for(lambda: http.get("/api/state").status_code == 200 and
             state(http)["safety"]["plant"]["connected"], "the robot's first state")
    # Motion waits for an operator reset; it is accepted once the data is fresh.
    wait_for(lambda: http.post("/api/estop/reset").status_code == 200 and
             state(http)["safety"]["motion_enabled"], "the reset to be accepted")
    response = http.post("/api/master", json={"theta1_rad_s": 0.05, "insertion_mm_s": 0.1})
    assert response.status_code == 200, (response.text, state(http)["safety"])
    wait_for(lambda: moving(http), "motion")


def test_kill_restart_reset_and_the_force_limit_end_to_end(setup) -> None:
    transport, port, http = setup
    assert http.post("/api/master", json={"theta1_rad_s": 0.05}).status_code == 409
    robot = Robot(transport, port)
    try:
        connect_and_move(http)
        assert "robot_session" not in state(http)["safety"]["plant"]
        # The e-stop sets the robot's own latch, and the console shows it acknowledged.
        assert http.post("/api/estop").status_code == 200
        plant = wait_for(lambda: state(http)["safety"]["plant"]["robot_stop_latched"] and
                         state(http)["safety"]["plant"], "the robot's acknowledgement")
        assert plant["authenticated"] and "acknowledged by the robot" in plant["detail"]
        assert not moving(http)
        connect_and_move(http)  # the reset releases the robot's latch: it moves again
        robot.kill()
        tripped = wait_for(lambda: state(http)["safety"]["tripped"], "a trip")
        assert set(tripped) & {"stale-sensor", "disconnected"}
        now = state(http)
        assert not moving(http) and not now["safety"]["motion_enabled"]
        stale = [t for t in now["safety"]["trips"] if t["reason"] == "stale-sensor"]
        if stale:  # held from 3 periods on, latched once the data is max_stale_s old
            values = stale[0]["values"]
            assert values["age_s"] >= now["safety"]["limits"]["max_stale_s"]
            assert values["age_periods"] >= now["safety"]["limits"]["max_stale_periods"]
        assert http.get("/api/health").json()["status"] == "ok"  # still serving
        stream_url = str(http.base_url).replace("http://", "ws://").rstrip("/") + \
            "/api/stream"
        with ws_client.connect(stream_url, open_timeout=10, proxy=None) as stream:
            streamed = json.loads(stream.recv(timeout=10))  # the stream says so too
        # (disconnected may latch between the two reads, 0.5 s after the stale trip)
        assert set(tripped) <= set(streamed["safety"]["tripped"]) <= \
            set(state(http)["safety"]["tripped"])
        assert "robot_session" not in streamed["safety"]["plant"]
        assert http.post("/api/estop/reset").status_code == 409  # robot still away
        assert http.post("/api/master", json={"theta1_rad_s": 0.05}).status_code == 409

        robot = Robot(transport, port)  # restarted
        wait_for(lambda: "robot-restarted" in state(http)["safety"]["tripped"],
                 "the restart to be seen")
        time.sleep(5 * PERIOD_S)
        assert not moving(http)  # reconnected, but held until the operator resets
        connect_and_move(http)
        robot.kill()

        # A force above the hard limit (a spike the robot's sensor reports).
        limit = state(http)["safety"]["limits"]["force_limit_mN"]
        # (2 s after the reset enables it: time for the test to see motion first)
        robot = Robot(transport, port, f"spike={2 * limit:g}@2")
        connect_and_move(http)
        trip = wait_for(lambda: [t for t in state(http)["safety"]["trips"]
                                 if t["reason"] == "force-limit"], "the force trip")[0]
        assert trip["values"]["force_mN"] > limit
        assert not moving(http)
        assert http.get("/api/health").json()["status"] == "ok"
    finally:
        robot.kill()


def test_fake_robot_command_line_errors_are_one_line() -> None:
    port = free_port(socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", port))
        result = subprocess.run([sys.executable, "-m", "server.cli", "fake-robot", "--port",
                                 str(port)], capture_output=True, text=True, timeout=60,
                                env=ENV)
    assert result.returncode == 2 and "already in use" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    for args, words in ((["--port", "0"], "--port"), (["--port", "9", "--fault", "x"],
                                                      "unknown fault"),
                        (["--port", "9", "--period", "5"], "--period"),
                        (["--port", "9", "--set", "nope=1"], "unknown key")):
        result = subprocess.run([sys.executable, "-m", "server.cli", "fake-robot", *args],
                                capture_output=True, text=True, timeout=60,
                                env=ENV)
        assert result.returncode == 2 and words in result.stderr, result.stderr
    for args, words in ((["--robot", "udp://127.0.0.1"], "robot address"),
                        (["--robot", "http://x:1"], "udp:// or tcp://"),
                        (["--force-limit", "-5"], "force_limit_mN"),
                        (["--set", "safety.nope=1"], "unknown safety key")):
        result = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--port", "0",
                                 *args], capture_output=True, text=True, timeout=60,
                                env=ENV)
        assert result.returncode == 2 and words in result.stderr, result.stderr


def without_key() -> dict[str, str]:
    return {k: v for k, v in ENV.items() if k != "RCM_ROBOT_KEY"}


def run_cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True,
                          text=True, timeout=60, env=env)


def test_the_robot_link_needs_a_key_or_the_insecure_flag(tmp_path) -> None:
    port = str(free_port(socket.SOCK_DGRAM))
    robot = ("fake-robot", "--port", port)
    serve = ("serve", "--port", "0", "--robot", f"udp://127.0.0.1:{port}")
    for command in (robot, serve):  # no key, no flag: one line on what to set up
        result = run_cli(*command, env=without_key())
        assert result.returncode == 2 and "RCM_ROBOT_KEY" in result.stderr
        assert "--robot-key-file" in result.stderr and \
            len(result.stderr.strip().splitlines()) == 1, result.stderr
    files = {"open.key": (0o644, KEY, "chmod 600"), "empty.key": (0o600, "", "at least 16"),
             "short.key": (0o600, "0123456789\n", "has 10 bytes")}
    for name, (mode, text, words) in files.items():
        path = tmp_path / name
        path.write_text(text)
        path.chmod(mode)
        for command in (robot, serve):
            result = run_cli(*command, "--robot-key-file", str(path), env=without_key())
            assert result.returncode == 2 and words in result.stderr, result.stderr
            assert KEY not in result.stderr
    result = run_cli(*robot, "--robot-key-file", str(tmp_path / "missing"),
                     env=without_key())
    assert result.returncode == 2 and "cannot read" in result.stderr
    result = run_cli(*robot, "--insecure-robot-link", env=ENV)  # a key and the flag
    assert result.returncode == 2 and "exclude each other" in result.stderr
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:  # serve stops there
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        result = run_cli("serve", "--port", str(busy.getsockname()[1]), "--robot",
                         f"udp://127.0.0.1:{port}", "--insecure-robot-link",
                         env=without_key())
    assert result.returncode == 2 and "already in use" in result.stderr
    assert "WARNING: --insecure-robot-link" in result.stderr


@pytest.mark.parametrize("insecure", [False, True], ids=["key-file", "insecure"])
def test_fake_robot_starts_with_a_key_file_or_warns_without_one(tmp_path,
                                                                insecure: bool) -> None:
    path = tmp_path / "robot.key"
    path.write_text(KEY + "\n")
    path.chmod(0o600)
    link = ["--insecure-robot-link"] if insecure else ["--robot-key-file", str(path)]
    process = subprocess.Popen([sys.executable, "-m", "server.cli", "fake-robot", "--port",
                                str(free_port(socket.SOCK_DGRAM)), *link],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=without_key())
    line = process.stdout.readline()  # type: ignore[union-attr]
    process.send_signal(signal.SIGINT)
    out, errors = process.communicate(timeout=20)
    out = line + out
    assert process.returncode == 0, errors
    assert ("INSECURE link" in line) == insecure and \
        ("authenticated link" in line) != insecure, line
    assert ("WARNING: --insecure-robot-link" in errors) == insecure
    assert KEY not in out + errors


def test_the_key_from_the_environment_is_checked_and_never_shown(tmp_path) -> None:
    key = key_from_options(None, {"RCM_ROBOT_KEY": f"  {KEY}\n"})
    assert key is not None and key.secret == KEY.encode() and KEY not in repr(key)
    assert key_from_options(None, {"RCM_ROBOT_KEY": ""}) is None
    with pytest.raises(RobotKeyError, match="has 5 bytes"):
        key_from_options(None, {"RCM_ROBOT_KEY": "short"})
    path = tmp_path / "robot.key"
    path.write_text("file key, 16 bytes or more")
    path.chmod(0o600)  # the file wins over the variable
    assert key_from_options(path, {"RCM_ROBOT_KEY": KEY}).secret == path.read_bytes()
    assert KEY.encode() not in repr(LoopSpec(load_scenario("phantom-master-slave"), {},
                                             RobotLink("udp://127.0.0.1:9", KEY.encode())
                                             )).encode()
