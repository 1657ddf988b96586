"""Recording and replay in the live console, through its HTTP API and stream, against a
real server in this process (uvicorn on a free 127.0.0.1 port, the loop at 10 ms,
viser on its internal port, a sessions directory of the test's own)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client as ws_client
from support import polling
from support.console import console_http, served_console

from server.web.app import Console
from sessions.reader import load_session


class Server:
    def __init__(self, console: Console, url: str) -> None:
        self.console = console
        self.url = url
        self.http = console_http(url)

    def get(self, path: str, **params: Any) -> dict[str, Any]:
        response = self.http.get(path, params=params)
        assert response.status_code == 200, response.text
        return response.json()

    def post(self, path: str, body: dict[str, Any] | None = None) -> httpx.Response:
        return self.http.post(path, json=body)

    def ok(self, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        response = self.post(path, body)
        assert response.status_code == 200, response.text
        return response.json()

    def stream_message(self) -> dict[str, Any]:
        with ws_client.connect(self.url.replace("http://", "ws://") + "/api/stream",
                               open_timeout=10) as socket:
            return json.loads(socket.recv(timeout=10))


wait_for = polling.waiter(15.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with served_console(tmp_path_factory.mktemp("sessions"), token=None) as served:
        yield Server(served.console, served.url)


@pytest.fixture(autouse=True)
def live_again(server: Server) -> Iterator[None]:
    """Each test leaves the console live, not recording, e-stop released."""
    yield
    server.post("/api/replay/stop")
    if server.get("/api/recording")["recording"]:
        server.post("/api/recording/stop")
    server.post("/api/estop/reset")
    server.post("/api/master", {})


@pytest.fixture(scope="module")
def recorded(server: Server) -> dict[str, Any]:
    """A session recorded through the API: master motion, a parameter change, an eye
    rotation, an e-stop and its reset."""
    started = server.ok("/api/recording/start", {"label": "api test"})
    server.ok("/api/master", {"theta1_rad_s": 0.05, "insertion_mm_s": 0.1})
    wait_for(lambda: server.get("/api/recording")["samples"] > 40)
    server.http.put("/api/params", json={"beta_mN": 80.0})
    server.ok("/api/eye-rotation", {"angle_rad": 0.15, "axis": [0, 1, 0], "duration_s": 0.3})
    wait_for(lambda: server.get("/api/recording")["samples"] > 120)
    server.ok("/api/estop")
    server.ok("/api/estop/reset")
    server.ok("/api/master", {"theta1_rad_s": -0.03})
    wait_for(lambda: server.get("/api/recording")["samples"] > 180)
    stopped = server.ok("/api/recording/stop")
    server.http.put("/api/params", json={"beta_mN": 100.0})
    server.ok("/api/master", {})
    return {"started": started, "stopped": stopped, "id": started["id"],
            "path": Path(stopped["last"]["path"])}


def test_recording_start_shows_the_file_and_lists_it_as_recording(server: Server) -> None:
    started = server.ok("/api/recording/start", {"label": "in progress"})
    assert started["recording"] is True and started["file"].endswith("-in-progress.mcap")
    assert Path(started["sessions_dir"], started["file"]).is_file()
    state = wait_for(lambda: (s := server.get("/api/recording"))["samples"] > 5 and s)
    assert state["elapsed_s"] > 0 and state["dropped"] == 0 and state["error"] is None
    listed = {e["id"]: e for e in server.get("/api/sessions")["sessions"]}
    assert listed[started["id"]]["status"] == "recording"  # not "damaged"
    assert server.http.delete(f"/api/sessions/{started['id']}").status_code == 409
    assert server.post("/api/replay/start", {"session": started["id"]}).status_code == 409
    again = server.post("/api/recording/start")
    assert again.status_code == 409 and "already recording" in again.json()["detail"]
    message = server.stream_message()
    assert message["recording"]["recording"] is True
    assert message["recording"]["file"] == started["file"]
    stopped = server.ok("/api/recording/stop")
    assert stopped["recording"] is False and stopped["last"]["file"] == started["file"]
    assert stopped["last"]["samples"] > 5 and stopped["last"]["error"] is None
    assert server.post("/api/recording/stop").status_code == 409
    assert server.post("/api/recording/start", {"label": 3}).status_code == 422


def test_a_recorded_session_is_listed_and_inspected(server: Server,
                                                    recorded: dict[str, Any]) -> None:
    listed = {e["id"]: e for e in server.get("/api/sessions")["sessions"]}
    entry = listed[recorded["id"]]
    assert entry["status"] == "ok" and entry["source"] == "console"
    assert entry["label"] == "api test" and entry["duration_s"] > 1.0
    assert entry["samples"] == recorded["stopped"]["last"]["samples"]
    inspected = server.get(f"/api/sessions/{recorded['id']}")
    schemas = {row["topic"]: row["schema"] for row in inspected["channels"]}
    assert schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/scene"] == "foxglove.SceneUpdate"
    assert inspected["starts_mid_run"] is True  # the twin was running before
    events = inspected["events"]
    assert events.get("eye-rotation") == 1 and events.get("estop") == 1
    assert events.get("params", 0) >= 1 and events.get("master", 0) >= 2


def test_resimulating_a_console_session(server: Server, recorded: dict[str, Any]) -> None:
    server.ok("/api/replay/start", {"session": recorded["id"]})
    same = server.ok("/api/replay/resim", {})
    assert same["status"] == "done" and same["identical"] is True, same
    # The catalogue's own route runs in the console's re-simulation process too.
    catalogue = server.ok(f"/api/sessions/{recorded['id']}/resim", {})
    assert catalogue["identical"] is True
    assert len(catalogue["overlay"]["rerun_force_mN"]) == same["original"]["steps"]
    other = server.ok("/api/replay/resim", {"set": ["beta_mN=20"]})
    assert other["status"] == "done" and other["identical"] is False
    assert other["changes"] == {"beta_mN": 20.0}
    for run in ("original", "rerun"):
        assert {"mean_force_mN", "peak_force_mN", "theta1_range_rad"} <= set(other[run])
    assert other["original"] == same["original"]
    assert server.get("/api/replay/resim") == other
    # The overlay: a re-run |tau| beside every recorded sample of the trace.
    trace = server.get("/api/replay/trace", until_index=150)["columns"]
    assert len(trace["rerun"]) == len(trace["norm"]) and None not in trace["rerun"]
    # Bad overrides get 400 and one line naming them, other bodies 422 (the former
    # shape with the one to use); all are refused at once and change nothing.
    for body, words in (({"set": ["beta_mN=-5"]}, "beta_mN"),
                        ({"set": ["nonsense"]}, "key=value"),
                        ({"set": ["safety.force_limit_mN=-1"]}, "safety.force_limit_mN"),
                        ({"set": ["eye.no_such_key=1"]}, "no_such_key")):
        response = server.post("/api/replay/resim", body)
        assert response.status_code == 400, (body, response.text)
        detail = response.json()["detail"]
        assert words in detail and "\n" not in detail, detail
    for body, words in (({"beta_mN": -5.0}, '{"set": ["beta_mN=-5.0"]}'),
                        ({"strategy": "magic"}, "strategy"), ({"gain": 1}, "gain")):
        response = server.post("/api/replay/resim", body)
        assert response.status_code == 422, (body, response.text)
        assert words in json.dumps(response.json()["detail"]).replace('\\"', '"')
    assert server.get("/api/replay/resim") == other


@pytest.mark.slow
def test_the_whole_paper_signal_set_resimulates_exactly_in_the_api_and_the_cli(
        server: Server) -> None:
    """The panel's "Paper signal set" recorded from before it starts until after it has
    played out (about 8 s at the console's 10 ms: the loop runs in real time)."""
    started = server.ok("/api/recording/start", {"label": "signal set"})
    wait_for(lambda: server.get("/api/recording")["samples"] > 3)
    server.ok("/api/master/preset", {"name": "signal-set"})
    wait_for(lambda: server.get("/api/master")["preset"] == "signal-set")
    polling.wait_for(lambda: server.get("/api/master")["preset"] is None, timeout_s=60)
    samples = server.get("/api/recording")["samples"]
    wait_for(lambda: server.get("/api/recording")["samples"] > samples + 3)
    stopped = server.ok("/api/recording/stop")["last"]
    assert stopped["error"] is None and stopped["dropped"] == 0
    session = load_session(stopped["path"])
    assert [e["data"]["reason"] for e in session.events if "preset_ended" in e["data"]] \
        == ["finished"]
    assert len(session.samples) > 800  # the 80 steps of 0.1 s, at 10 ms

    catalogue = server.ok(f"/api/sessions/{started['id']}/resim", {})
    assert catalogue["identical"] is True, catalogue["first_difference"]
    assert catalogue["original"]["steps"] == len(session.samples)
    replayed = server.ok("/api/replay/resim", {"session": started["id"]})
    assert replayed["status"] == "done" and replayed["identical"] is True
    cli = subprocess.run([sys.executable, "-m", "server.cli", "resim", started["id"],
                          "--dir", str(server.console.sessions_dir), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout)["identical"] is True


def test_resim_of_a_chosen_session_starts_its_replay(server: Server,
                                                     recorded: dict[str, Any]) -> None:
    server.ok("/api/master", {"theta1_rad_s": 0.02})
    refused = server.post("/api/replay/resim", {"session": recorded["id"],
                                                "set": ["safety.force_limit_mN=-1"]})
    assert refused.status_code == 400, refused.text
    assert server.get("/api/replay")["active"] is False  # no replay was started
    assert server.get("/api/master")["theta1_rad_s"] == 0.02  # the master still drives
    result = server.ok("/api/replay/resim", {"session": recorded["id"], "strategy": "fixed"})
    assert result["status"] == "done" and result["strategy"] == "fixed"
    assert result["rerun"]["strategy"] == "fixed"
    assert server.get("/api/replay")["session"] == recorded["id"]


def test_replay_play_pause_speed_seek_stop(server: Server, recorded: dict[str, Any]) -> None:
    session = load_session(recorded["path"])
    state = server.ok("/api/replay/start", {"session": recorded["id"]})
    assert state["active"] and state["session"] == recorded["id"]
    assert state["position_s"] == 0.0 and not state["playing"] and state["index"] == 0
    assert state["duration_s"] == pytest.approx(session.sample_times_s[-1])
    server.ok("/api/replay/speed", {"speed": 4})
    server.ok("/api/replay/play")
    moving = wait_for(lambda: (s := server.get("/api/replay"))["position_s"] > 0.5 and s)
    assert moving["playing"] and moving["speed"] == 4.0
    paused = server.ok("/api/replay/pause")
    time.sleep(0.2)
    assert server.get("/api/replay")["position_s"] == paused["position_s"]
    for bad in (0.1, 9, "fast"):
        assert server.post("/api/replay/speed", {"speed": bad}).status_code == 422
    assert server.get("/api/replay")["speed"] == 4.0

    # Seeking is in twin time (the session has no reset: the timeline is twin time).
    middle = session.samples[len(session.samples) // 2]["t_s"]
    seeked = server.ok("/api/replay/seek", {"timeline_s": middle})
    assert seeked["index"] == len(session.samples) // 2
    assert seeked["t_s"] == seeked["timeline_s"] == middle and seeked["run"] == 1
    assert seeked["generation"] > paused["generation"]
    assert server.post("/api/replay/seek", {"timeline_s": "later"}).status_code == 422
    assert server.post("/api/replay/seek", {"time_s": middle}).status_code == 422

    # The stream shows the replayed sample, with the recorded parameters, and the live
    # e-stop state; the trace the page redraws ends at that sample.
    message = server.stream_message()
    replayed = session.samples[seeked["index"]]
    assert message["replay"]["session"] == recorded["id"]
    assert message["replay"]["index"] == seeked["index"]
    assert message["t_s"] == replayed["t_s"] and message["q_mm"] == replayed["q_mm"]
    assert message["force_mN"] == replayed["force_mN"]
    assert message["params"]["beta_mN"] == 80.0  # changed before the middle
    assert message["estop"] is False and message["live"]["t_s"] > 0
    trace = server.get("/api/replay/trace", until_index=seeked["index"])["columns"]
    assert trace["t"][-1] == replayed["t_s"] and trace["norm"][-1] == replayed["force_mN"]["norm"]
    assert trace["t"] == sorted(trace["t"]) and trace["t"][-1] - trace["t"][0] <= 20.0

    # The scene poses the twin with the replayed sample; motion controls are off.
    scene = server.console.scene
    wait_for(lambda: scene.view.displayed_replay == (recorded["id"], seeked["index"]))
    assert list(scene.view.displayed_q_mm) == replayed["q_mm"]
    wait_for(lambda: "REPLAY" in scene.panel.status_md.content)
    wait_for(lambda: all(handle.disabled for handle in scene.panel._motion_controls))

    stopped = server.ok("/api/replay/stop")
    assert stopped["active"] is False
    assert server.stream_message()["replay"] is None
    wait_for(lambda: scene.view.displayed_replay is None)
    wait_for(lambda: not any(handle.disabled for handle in scene.panel._motion_controls))
    assert server.post("/api/replay/play").status_code == 409


def test_the_live_twin_holds_still_during_a_replay(server: Server,
                                                   recorded: dict[str, Any]) -> None:
    server.ok("/api/master", {"theta1_rad_s": 0.04})
    server.ok("/api/replay/start", {"session": recorded["id"]})
    master = wait_for(lambda: (m := server.get("/api/master"))["theta1_rad_s"] == 0.0 and m)
    assert master["preset"] is None
    for path, body in (("/api/master", {"theta1_rad_s": 0.05}),
                       ("/api/master/preset", {"name": "sweep"}),
                       ("/api/eye-rotation", {"angle_rad": 0.1}), ("/api/reset", None)):
        response = server.post(path, body)
        assert response.status_code == 409 and "replay" in response.json()["detail"], path
    assert server.post("/api/master", {}).status_code == 200  # stopping is always allowed
    assert server.post("/api/estop").status_code == 200  # and so is the emergency stop
    live = server.get("/api/state")
    assert live["estop"] is True and server.stream_message()["estop"] is True
    t_before = live["t_s"]
    wait_for(lambda: server.get("/api/state")["t_s"] > t_before)  # the loop keeps running


def test_replay_requests_that_cannot_be_served(server: Server) -> None:
    sessions_dir = server.console.sessions_dir
    (sessions_dir / "20240101-000000-broken.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    for body, status in (({"session": "../etc"}, 400), ({"session": "nope"}, 404),
                         ({"session": "20240101-000000-broken"}, 422), ({}, 422)):
        response = server.post("/api/replay/start", body)
        assert response.status_code == status, (body, response.text)
    assert server.get("/api/replay")["active"] is False
    for path in ("/api/replay/play", "/api/replay/pause"):
        assert server.post(path).status_code == 409
    assert server.post("/api/replay/seek", {"timeline_s": 1.0}).status_code == 409
    assert server.http.get("/api/replay/trace").status_code == 409
    assert server.post("/api/replay/resim", {}).status_code == 409
    assert server.post("/api/replay/stop").status_code == 200  # nothing on: no error


def test_a_replay_pauses_at_its_end_and_plays_again_from_the_start(
        server: Server, recorded: dict[str, Any]) -> None:
    state = server.ok("/api/replay/start", {"session": recorded["id"]})
    server.ok("/api/replay/speed", {"speed": 8})
    server.ok("/api/replay/seek", {"timeline_s": state["timeline_end_s"] - 0.5})
    server.ok("/api/replay/play")
    ended = wait_for(lambda: (s := server.get("/api/replay"))["ended"] and s)
    assert not ended["playing"] and ended["position_s"] == ended["duration_s"]
    assert ended["index"] == ended["samples"] - 1
    again = server.ok("/api/replay/play")
    assert again["playing"] and again["position_s"] < 1.0 and not again["ended"]
