"""GET /api/compare (`server.web.compare_api`): two sessions, or a session and the
console's latest re-run of it; both runs' thinned traces and metrics, and the refusals."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from support.sessions import hand_driven_session, scripted_session

from controller.metrics import relative_metrics
from server.web import compare_api
from server.web.compare_api import make_compare_router, reference_index
from sessions.catalogue import inspect_session
from sessions.compare import TRACE_COLUMNS, session_traces
from sessions.player import ConsolePlayer

FIXED = "20250101-100000-fixed"
ADAPTIVE = "20250101-100500-adaptive"
LIVE = "20250101-110000-live"


@pytest.fixture(scope="module")
def sessions_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("sessions")
    scripted_session(directory / f"{FIXED}.mcap", "fixed")
    scripted_session(directory / f"{ADAPTIVE}.mcap", "adaptive")
    hand_driven_session(directory / f"{LIVE}.mcap", steps=60)
    (directory / "20250101-120000-broken.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    return directory


class Served:
    def __init__(self, client: TestClient, player: ConsolePlayer,
                 recording: set[Path]) -> None:
        self.client = client
        self.player = player
        self.recording = recording

    def get(self, **params: Any) -> Any:
        return self.client.get("/api/compare", params=params)

    def rerun(self, **params: Any) -> Any:
        return self.client.get("/api/compare/rerun", params=params)


@pytest.fixture(scope="module")
def served(sessions_dir: Path) -> Iterator[Served]:
    player = ConsolePlayer(sessions_dir)
    recording: set[Path] = set()
    app = FastAPI()
    app.include_router(make_compare_router(sessions_dir, player, lambda: recording))
    try:
        with TestClient(app) as client:
            yield Served(client, player, recording)
    finally:
        player.close()


def test_two_sessions_side_by_side(served: Served, sessions_dir: Path) -> None:
    response = served.get(a=ADAPTIVE, b=FIXED)
    assert response.status_code == 200, response.text
    body = response.json()
    adaptive, fixed = body["runs"]
    assert [adaptive["id"], fixed["id"]] == [ADAPTIVE, FIXED]
    assert body["reference"] == 1  # the fixed run, as the paper measures the reduction
    for run, name in ((adaptive, ADAPTIVE), (fixed, FIXED)):
        inspected = inspect_session(sessions_dir / f"{name}.mcap")
        assert run["metrics"] == inspected["metrics"]
        assert run["strategy"] == inspected["strategy"] and run["params"] == inspected["params"]
        columns = run["traces"]["columns"]
        assert set(columns) == set(TRACE_COLUMNS)
        assert run["traces"]["samples"] == inspected["samples"]
        assert len(columns["t"]) == run["traces"]["points"] == inspected["samples"]
        assert max(columns["norm"]) == pytest.approx(inspected["metrics"]["peak_force_mN"])
    assert fixed["relative"] is None
    assert adaptive["relative"] == pytest.approx(
        relative_metrics(adaptive["metrics"], fixed["metrics"]))
    assert adaptive["relative"]["force_reduction_pct"] > 0


def test_each_run_draws_its_own_beta(served: Served) -> None:
    live = served.get(a=LIVE, b=FIXED).json()["runs"][0]["traces"]["columns"]
    # The hand-driven session changes beta to 60 mN at its tenth sample.
    assert live["beta"][:10] == [100.0] * 10 and set(live["beta"][10:]) == {60.0}
    assert live["betaC"][10] == 60.0 + 100.0


def test_a_long_session_is_thinned_and_keeps_its_peak(served: Served,
                                                      sessions_dir: Path) -> None:
    app = FastAPI()
    app.include_router(make_compare_router(sessions_dir, served.player, lambda: (),
                                           max_points=10))
    with TestClient(app) as client:
        body = client.get("/api/compare", params={"a": ADAPTIVE, "b": FIXED}).json()
    run = body["runs"][0]
    inspected = inspect_session(sessions_dir / f"{ADAPTIVE}.mcap")
    assert run["traces"]["points"] <= 10 < run["traces"]["samples"]
    assert max(run["traces"]["columns"]["norm"]) == pytest.approx(
        inspected["metrics"]["peak_force_mN"])
    assert run["metrics"] == inspected["metrics"]  # computed from every sample


def test_a_session_and_its_rerun(served: Served) -> None:
    refused = served.rerun(a=LIVE)
    assert refused.status_code == 409 and "re-simulate it first" in refused.text
    served.player.start(LIVE)
    served.player.resimulate(None, ["beta_mN=20"])
    response = served.rerun(a=LIVE)
    assert response.status_code == 200, response.text
    recorded, rerun = response.json()["runs"]
    resim = served.player.resim_state()
    assert rerun["kind"] == "rerun" and rerun["changes"] == {"beta_mN": 20.0}
    assert rerun["metrics"] == resim["rerun"] and rerun["title"] == f"re-run of {LIVE} " \
        "(beta_mN=20)"
    assert rerun["params"]["beta_mN"] == 20.0
    columns = rerun["traces"]["columns"]
    assert set(columns["beta"]) == {20.0}  # held for the whole re-run
    assert columns["t"] == recorded["traces"]["columns"]["t"]
    assert max(columns["norm"]) == pytest.approx(resim["rerun"]["peak_force_mN"])
    assert columns["norm"] != recorded["traces"]["columns"]["norm"]
    # The recorded run's numbers are those the stream's replay state does not carry.
    assert "rerun_traces" not in served.player.state()["resim"]
    # Another session has no re-run.
    assert served.rerun(a=FIXED).status_code == 409
    served.player.stop()


@pytest.mark.parametrize(("params", "status", "words"), [
    ({"a": ADAPTIVE}, 422, "missing"),
    ({"a": "../etc", "b": FIXED}, 400, "invalid session id"),
    ({"a": ADAPTIVE, "b": "nope"}, 404, "no session"),
    ({"a": ADAPTIVE, "b": "20250101-120000-broken"}, 422, "broken"),
    ({"a": ADAPTIVE, "b": "x" * 201}, 422, "string_too_long"),
])
def test_requests_that_cannot_be_answered(served: Served, params: dict[str, Any],
                                          status: int, words: str) -> None:
    response = served.get(**params)
    assert response.status_code == status, response.text
    assert words in response.text


def test_a_session_being_recorded_is_not_compared(served: Served, sessions_dir: Path) -> None:
    served.recording.add(sessions_dir / f"{FIXED}.mcap")
    try:
        response = served.get(a=ADAPTIVE, b=FIXED)
    finally:
        served.recording.clear()
    assert response.status_code == 409 and "being recorded" in response.text


def test_comparisons_at_once_are_bounded(served: Served, sessions_dir: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A request over MAX_COMPARISONS already reading is refused, not queued."""
    release = threading.Event()
    reading = threading.Semaphore(0)

    def slow(path: Path, max_points: int) -> dict[str, Any]:
        reading.release()
        release.wait(10)
        return session_traces(path, max_points)

    monkeypatch.setattr(compare_api, "session_traces", slow)
    app = FastAPI()
    app.include_router(make_compare_router(sessions_dir, served.player, lambda: ()))
    with TestClient(app) as client:
        results: list[int] = []
        threads = [threading.Thread(target=lambda: results.append(client.get(
            "/api/compare", params={"a": ADAPTIVE, "b": FIXED}).status_code))
            for _ in range(compare_api.MAX_COMPARISONS)]
        for thread in threads:
            thread.start()
        for _ in threads:
            assert reading.acquire(timeout=10)
        refused = client.get("/api/compare", params={"a": ADAPTIVE, "b": FIXED})
        release.set()
        for thread in threads:
            thread.join(10)
    assert refused.status_code == 409 and "try again" in refused.text
    assert results == [200] * compare_api.MAX_COMPARISONS


def test_the_reference_is_the_fixed_run_when_one_is() -> None:
    assert reference_index(("adaptive", "fixed")) == 1
    assert reference_index(("fixed", "adaptive")) == 0
    assert reference_index(("adaptive", "airs")) == 0
    assert reference_index(("fixed", "fixed")) == 0
