"""The console's HTTP and websocket contract, against a real server in this process
(uvicorn on a free 127.0.0.1 port, the loop at 10 ms, viser on its internal port)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import websockets.sync.client as ws_client
from support import polling
from support.console import console_http, served_console

from controller.step import MODULES
from server.web.app import Console

STATE_KEYS = {"step", "t_s", "q_mm", "force_mN", "theta_rad", "rcm_point_mm", "trocar_mm",
              "strategy", "module", "estop", "params", "paused", "loop", "master_command",
              "preset", "pivot_mm", "tip_mm", "tool_axis", "eye_rotation", "master"}
TUNABLE = {"strategy", "beta_mN", "c_mN", "l_r", "airs_C", "thetadot_max_rad_s"}


class Server:
    def __init__(self, console: Console, url: str) -> None:
        self.console = console
        self.url = url
        self.http = console_http(url, timeout_s=10)

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://")

    def state(self) -> dict[str, Any]:
        response = self.http.get("/api/state")
        assert response.status_code == 200
        return response.json()

    def post(self, path: str, body: dict[str, Any] | None = None) -> httpx.Response:
        return self.http.post(path, json=body)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with served_console(tmp_path_factory.mktemp("sessions"), token=None) as served:
        yield Server(served.console, served.url)


@pytest.fixture(autouse=True)
def fresh_twin(server: Server) -> Iterator[None]:
    """Each test starts from a released e-stop, a running, reset twin and its params."""
    initial = server.console.scenario.controller.to_dict()
    yield
    server.post("/api/estop/reset")
    server.post("/api/resume")
    server.post("/api/master", {})
    server.http.put("/api/params", json={k: initial[k] for k in TUNABLE})
    server.post("/api/reset")


wait_for = polling.waiter(10.0)


def test_health_and_state_contract(server: Server) -> None:
    health = server.http.get("/api/health").json()
    assert health["status"] == "ok" and health["loop_running"] is True
    state = server.state()
    assert set(state) >= STATE_KEYS
    assert len(state["q_mm"]) == 5 and len(state["theta_rad"]) == 2
    assert set(state["force_mN"]) == {"a", "b", "c", "x", "y", "z", "norm"}
    assert len(state["rcm_point_mm"]) == 3 and len(state["trocar_mm"]) == 3
    assert state["module"] in MODULES and state["estop"] is False
    assert set(state["params"]) >= TUNABLE
    assert {"rate_hz", "period_p50_ms", "period_p99_ms", "overruns", "dropped"} <= \
        set(state["loop"])
    assert {"stream", "scene"} <= set(state["loop"]["dropped"])
    later = wait_for(lambda: (s := server.state())["t_s"] > state["t_s"] and s)
    assert later["step"] > state["step"]


def test_params_partial_update_and_invalid_values(server: Server) -> None:
    before = server.http.get("/api/params").json()
    response = server.http.put("/api/params", json={"beta_mN": 80.0, "strategy": "airs"})
    assert response.status_code == 200, response.text
    assert response.json()["params"]["beta_mN"] == 80.0
    after = server.http.get("/api/params").json()
    assert after == {**before, "beta_mN": 80.0, "strategy": "airs"}
    assert server.state()["params"]["strategy"] == "airs"

    for body, words in (({"beta_mN": -3}, "beta_mN"), ({"strategy": "magic"}, "strategy"),
                        ({"l_r": "fast"}, "l_r"), ({"gain": 2}, "gain")):
        response = server.http.put("/api/params", json=body)
        assert response.status_code == 422, body
        assert words in json.dumps(response.json()["detail"])
    assert server.http.get("/api/params").json() == after


def test_api_changes_show_in_the_panel(server: Server) -> None:
    controls = server.console.scene.panel.param_controls
    server.http.put("/api/params", json={"beta_mN": 135.0, "strategy": "fixed",
                                         "c_mN": 900.0})
    wait_for(lambda: controls["beta_mN"].value == 135.0)
    wait_for(lambda: controls["strategy"].value == "fixed")
    # Beyond the slider's range: the slider grows to show the value.
    wait_for(lambda: controls["c_mN"].value == 900.0 and controls["c_mN"].max >= 900.0)


def test_master_command_moves_the_twin_and_the_scene(server: Server) -> None:
    server.http.put("/api/params", json={"strategy": "fixed"})
    scene = server.console.scene
    start = server.state()
    response = server.post("/api/master", {"theta1_rad_s": 0.05, "insertion_mm_s": 0.2})
    assert response.status_code == 200, response.text
    master = server.http.get("/api/master").json()
    assert master["theta1_rad_s"] == 0.05 and master["theta2_rad_s"] == 0.0
    moved = wait_for(lambda: (s := server.state())["theta_rad"][0] > start["theta_rad"][0]
                     + 0.01 and s)
    assert moved["q_mm"][4] > start["q_mm"][4]
    assert moved["master"]["theta1_rad_s"] == 0.05
    wait_for(lambda: scene.view.displayed_q_mm[4] > start["q_mm"][4] + 0.1)
    for body in ({"theta1_rad_s": 3.0}, {"insertion_mm_s": 1e3}, {"theta2_rad_s": "x"},
                 {"speed": 1}):
        assert server.post("/api/master", body).status_code == 422, body
    assert server.http.get("/api/master").json()["theta1_rad_s"] == 0.05


def test_presets(server: Server) -> None:
    presets = server.http.get("/api/master").json()["presets"]
    assert {"signal-set", "sweep"} <= set(presets)
    assert server.post("/api/master/preset", {"name": "nope"}).status_code == 422
    assert server.post("/api/master/preset", {"name": "signal-set"}).status_code == 200
    state = wait_for(lambda: (s := server.state())["preset"] == "signal-set" and s)
    assert state["master"]["theta1_rad_s"] != 0.0
    server.post("/api/master", {})
    assert server.state()["preset"] is None


def test_emergency_stop_latches_until_reset(server: Server) -> None:
    server.post("/api/master", {"theta1_rad_s": 0.05})
    response = server.post("/api/estop")
    assert response.status_code == 200 and response.json()["kind"] == "estop"
    stopped = server.state()
    assert stopped["estop"] is True and stopped["master_command"]["theta1_rad_s"] == 0.0
    refused = server.post("/api/master", {"theta1_rad_s": 0.05})
    assert refused.status_code == 409 and "emergency stop" in refused.json()["detail"]
    assert server.post("/api/master/preset", {"name": "sweep"}).status_code == 409
    later = wait_for(lambda: (s := server.state())["step"] > stopped["step"] + 5 and s)
    assert later["qdot_cmd_mm_s"] == [0.0] * 5 and later["learning"] is False
    assert later["estop"] is True
    assert server.post("/api/estop/reset").status_code == 200
    assert server.state()["estop"] is False
    assert server.post("/api/master", {"theta1_rad_s": 0.05}).status_code == 200


def test_eye_rotation_pause_reset(server: Server) -> None:
    ok = server.post("/api/eye-rotation", {"angle_rad": math.pi / 18, "axis": [0, 1, 0],
                                           "duration_s": 0.3})
    assert ok.status_code == 200 and ok.json()["kind"] == "eye-rotation"
    for body in ({"angle_rad": 3.0}, {"angle_rad": 0.1, "axis": [0, 0, 0]},
                 {"angle_rad": 0.1, "duration_s": -1}, {"angle_rad": 0.1, "axis": [1, 0]}):
        assert server.post("/api/eye-rotation", body).status_code == 422, body
    wait_for(lambda: server.state()["force_mN"]["norm"] > 0)

    assert server.post("/api/pause").status_code == 200
    paused = server.state()
    time.sleep(0.2)
    assert server.state()["t_s"] == paused["t_s"] and server.state()["paused"] is True
    assert server.post("/api/resume").status_code == 200
    wait_for(lambda: server.state()["t_s"] > paused["t_s"])

    assert server.post("/api/reset-learning").status_code == 200
    reset = server.post("/api/reset")
    assert reset.status_code == 200 and reset.json()["step"] == 0
    assert server.state()["t_s"] < paused["t_s"]


def test_page_docs_and_viser_are_served_on_one_origin(server: Server) -> None:
    page = server.http.get("/")
    assert page.status_code == 200 and 'src="/viser/"' in page.text
    for asset in ("/static/console.js", "/static/console.css", "/static/uPlot.iife.min.js"):
        assert server.http.get(asset).status_code == 200, asset
    assert server.http.get("/docs").status_code == 200
    paths = server.http.get("/openapi.json").json()["paths"]
    assert {"/api/state", "/api/params", "/api/master", "/api/eye-rotation", "/api/estop",
            "/api/estop/reset", "/api/reset", "/api/health"} <= set(paths)
    viser_page = server.http.get("/viser/")
    assert viser_page.status_code == 200 and "Viser" in viser_page.text
    assert server.http.get("/viser").status_code in (200, 307)
    assert server.http.get("/viser/no-such-file.js").status_code == 404

    import viser

    protocol = f"viser-v{viser.__version__}"
    with ws_client.connect(f"{server.ws_url}/viser", subprotocols=[protocol],
                           open_timeout=10, max_size=None, proxy=None) as socket:
        assert socket.subprotocol == protocol
        assert isinstance(socket.recv(timeout=10), bytes)


def read_stream(server: Server, count: int) -> list[dict[str, Any]]:
    with ws_client.connect(f"{server.ws_url}/api/stream", open_timeout=10,
                           proxy=None) as socket:
        return [json.loads(socket.recv(timeout=5)) for _ in range(count)]


def test_stream_sends_new_states_at_30_hz_or_more(server: Server) -> None:
    messages = read_stream(server, 40)
    assert set(messages[0]) >= STATE_KEYS
    steps = [m["step"] for m in messages]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # never a repeat
    gaps = np.diff([m["t_s"] for m in messages])
    # In twin time, which is not disturbed by how busy the test machine is.
    assert float(np.median(gaps)) <= 1 / 30


def test_clients_that_vanish_or_stop_reading_hold_up_nobody(server: Server) -> None:
    base_clients = server.console.hub.clients
    url = f"{server.ws_url}/api/stream"
    # A client that disconnects mid-stream, without a closing handshake.
    vanishing = ws_client.connect(url, proxy=None, ping_interval=None)
    vanishing.recv(timeout=5)
    vanishing.socket.close()
    # One that stops reading (its library stops draining the socket after 16 frames,
    # so the server's writes back up), and ten that read.
    stalled = ws_client.connect(url, proxy=None, ping_interval=None, max_queue=16)
    readers = [ws_client.connect(url, proxy=None, ping_interval=None, max_queue=None)
               for _ in range(10)]
    try:
        start = server.state()
        time.sleep(1.5)
        for reader in readers:
            first = json.loads(reader.recv(timeout=5))
            for _ in range(20):
                reader.recv(timeout=5)
            last = json.loads(reader.recv(timeout=5))
            assert last["step"] > first["step"]
        end = server.state()
        assert end["step"] > start["step"]
        stats = end["loop"]
        print(f"\nloop with 10 readers + 1 stalled: {stats['rate_hz']:.1f} Hz, period p50 "
              f"{stats['period_p50_ms']:.2f} ms, p99 {stats['period_p99_ms']:.2f} ms, "
              f"overruns {stats['overruns']}")
        assert stats["period_p50_ms"] == pytest.approx(10.0, rel=0.5)
        assert server.console.hub.clients >= base_clients + 11
    finally:
        for reader in readers:
            reader.close()
        stalled.socket.close()
    wait_for(lambda: server.console.hub.clients == base_clients)
    assert len(read_stream(server, 3)) == 3


def test_while_paused_the_stream_goes_on_and_shows_a_stop_latched_then(
        server: Server) -> None:
    server.post("/api/pause")
    try:
        with ws_client.connect(f"{server.ws_url}/api/stream", open_timeout=10,
                               proxy=None) as socket:
            socket.recv(timeout=5)
            server.post("/api/estop")
            # The page takes a second without a message as a lost link.
            messages = [json.loads(socket.recv(timeout=1.0)) for _ in range(10)]
        assert messages[-1]["estop"] and messages[-1]["paused"]
        assert len({m["step"] for m in messages}) == 1  # the same sample: nothing new
    finally:
        server.post("/api/estop/reset")
        server.post("/api/resume")
