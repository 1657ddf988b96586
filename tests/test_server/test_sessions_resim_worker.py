"""The re-simulation worker runs one request at a time and refuses, rather than queues,
the next: a queue would hold one web-server thread per waiting request. The sessions
API answers such a request 409."""

from __future__ import annotations

import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from support.sessions import scripted_session

from server.web.sessions_api import make_router
from sessions.resim_worker import ResimBusyError, ResimWorker


class HeldExecutor:
    """Stands in for the worker's process: each submitted run waits for `release`."""

    def __init__(self) -> None:
        self.started = threading.Event()
        self.release = threading.Event()

    def submit(self, fn: Any, *args: Any) -> Future[Any]:
        future: Future[Any] = Future()

        def run() -> None:
            self.started.set()
            self.release.wait(10)
            future.set_result({"ran": args[0]})

        threading.Thread(target=run, daemon=True).start()
        return future


@pytest.fixture
def held(monkeypatch: pytest.MonkeyPatch) -> tuple[ResimWorker, HeldExecutor]:
    worker, executor = ResimWorker(), HeldExecutor()
    monkeypatch.setattr(worker, "_executor", lambda: executor)
    return worker, executor


def test_a_second_run_while_one_runs_is_refused(held: tuple[ResimWorker, HeldExecutor]
                                                ) -> None:
    worker, executor = held
    results: list[Any] = []
    first = threading.Thread(target=lambda: results.append(worker.run("a.mcap", None, [])))
    first.start()
    assert executor.started.wait(10)
    with pytest.raises(ResimBusyError, match="running"):
        worker.run("b.mcap", None, [])
    executor.release.set()
    first.join(10)
    assert results == [{"ran": "a.mcap"}]
    assert worker.run("c.mcap", None, []) == {"ran": "c.mcap"}  # free again


def test_the_api_answers_409_while_a_re_simulation_runs(
        tmp_path: Path, held: tuple[ResimWorker, HeldExecutor]) -> None:
    worker, executor = held
    scripted_session(tmp_path / "run.mcap")
    app = FastAPI()
    app.include_router(make_router(tmp_path, worker=worker))
    client = TestClient(app)
    answers: list[int] = []
    first = threading.Thread(target=lambda: answers.append(
        client.post("/api/sessions/run/resim", json={"set": ["beta_mN=50"]}).status_code))
    first.start()
    try:
        assert executor.started.wait(10)
        busy = client.post("/api/sessions/run/resim", json={"set": ["beta_mN=60"]})
        assert busy.status_code == 409 and "running" in busy.json()["detail"]
    finally:
        executor.release.set()
        first.join(10)
    assert answers == [200]
