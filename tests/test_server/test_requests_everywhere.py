"""A request or a parameter is defined once (controller.requests, controller.params) and
is then handled by the loop, routed by the API with its body, and listed in the README:
every definition has each, and a new one needs only its definition and its handler."""

from __future__ import annotations

import dataclasses
from concurrent.futures import Future
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from controller.bounds import Bounds
from controller.events import EventKind
from controller.params import PARAMS
from controller.requests import REQUESTS, Request, bounded
from controller.scenario import load_scenario
from controller.simulation import Simulation
from server.cli.params import params_table
from server.runtime.loop import ControlLoop
from server.runtime.presets import paper_presets
from server.web import loop_api
from server.web.bodies import body_for

README = Path(__file__).resolve().parents[2] / "README.md"


@dataclass(frozen=True)
class HoldInsertion(Request):
    """Hold the tool's insertion for a while (the README's worked example)."""

    path = "/hold-insertion"
    duration_s: float = bounded(Bounds("how long to hold", "s", 0.0, 10.0), 1.0)


class RecordingLoop:
    """A stand-in for the loop process: answers every request at once, keeps them."""

    def __init__(self) -> None:
        self.requests: list[Request] = []

    def request(self, request: Request) -> Future[Any]:
        self.requests.append(request)
        future: Future[Any] = Future()
        future.set_result({"kind": type(request).__name__})
        return future


def _app(loop: RecordingLoop) -> TestClient:
    console = SimpleNamespace(loop=loop, player=SimpleNamespace(session_id=None))
    app = FastAPI()
    app.include_router(loop_api.api_router(console))  # type: ignore[arg-type]
    return TestClient(app)


def test_every_request_has_a_handler_a_route_and_a_body_from_its_fields() -> None:
    assert set(ControlLoop.HANDLERS) == set(REQUESTS)
    client = _app(RecordingLoop())
    paths = client.get("/openapi.json").json()["paths"]
    for request in REQUESTS:
        operation = paths["/api" + request.path][request.method.lower()]
        assert operation["summary"] == request.summary()
        body = body_for(request)
        fields = [f.name for f in dataclasses.fields(request) if f.name != "source"]
        if request.__name__ == "SetParams":
            assert body is not None and list(body.model_fields) == list(PARAMS)
        elif not fields:
            assert body is None and "requestBody" not in operation
        else:
            assert body is not None and list(body.model_fields) == fields


def test_a_body_states_each_bound_of_the_definition() -> None:
    schema = body_for(REQUESTS[0]).model_json_schema()  # type: ignore[union-attr]
    for name, bounds in PARAMS.items():
        prop = schema["properties"][name]
        options = prop["anyOf"]
        if bounds.choices is not None:
            assert options[0]["enum"] == list(bounds.choices)
            continue
        number = options[0]
        assert number.get("exclusiveMinimum" if bounds.open_low else "minimum") == bounds.low
        assert number.get("exclusiveMaximum" if bounds.open_high else "maximum") == bounds.high
        assert prop["description"] == bounds.description


def test_a_new_request_needs_only_its_definition_and_its_handler(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The API: a route and a body from the definition alone.
    monkeypatch.setattr(loop_api, "REQUESTS", (*REQUESTS, HoldInsertion))
    loop = RecordingLoop()
    client = _app(loop)
    assert client.post("/api/hold-insertion", json={"duration_s": 2.0}).status_code == 200
    refused = client.post("/api/hold-insertion", json={"duration_s": 11.0})
    assert refused.status_code == 422 and "duration_s" in refused.text
    assert client.post("/api/hold-insertion", json={"held": 1}).status_code == 422
    assert loop.requests == [HoldInsertion(2.0)]

    # The loop: one handler more in its table.
    def hold_insertion(self: ControlLoop, request: HoldInsertion) -> dict[str, Any]:
        return self._emit(EventKind.MASTER, {"held_s": request.duration_s,
                                             "source": request.source})

    monkeypatch.setitem(ControlLoop.HANDLERS, HoldInsertion, hold_insertion)
    base = load_scenario("phantom-master-slave")
    control = ControlLoop(Simulation.from_scenario(replace(base, events=())),
                          paper_presets(base))
    events: list[tuple[str, dict[str, Any]]] = []
    control.add_event_listener(lambda kind, step, t_s, data: events.append((kind, data)))
    held = control.request(HoldInsertion(2.0, source="panel"))
    too_long = control.request(HoldInsertion(11.0))
    control.tick()
    assert held.result(0)["held_s"] == 2.0
    with pytest.raises(ValueError, match="duration_s must be in"):
        too_long.result(0)
    assert events == [("master", {"held_s": 2.0, "source": "panel"})]


def test_a_request_the_loop_has_no_handler_for_is_refused() -> None:
    base = load_scenario("phantom-master-slave")
    control = ControlLoop(Simulation.from_scenario(base), {})
    with pytest.raises(ValueError, match="unknown loop request"):
        control.request(HoldInsertion()).result(0)


def test_the_readme_lists_the_parameters_as_params_has_them() -> None:
    assert params_table() in README.read_text(encoding="utf-8"), \
        "the README's parameter table differs from `rcm-console params`; paste its output"
