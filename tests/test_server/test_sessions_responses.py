"""The OpenAPI document declares what the routes answer: each error answer a route
gives is among its operation's responses, with the error body ({"detail": ...}); a
method no route takes is 405 (not the guard's 403), a change without a token 401 even
while wrong tokens are refused, and what the schema calls valid is taken."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.console import BEARER, Served, served_console
from support.sessions import scripted_session

from server.web.auth import MAX_WRONG_TOKENS
from server.web.responses import ERROR_BODY


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    sessions = tmp_path_factory.mktemp("sessions")
    scripted_session(sessions / "20260101-120000.mcap")
    with served_console(sessions) as served:
        yield served


@pytest.fixture(scope="module")
def document(served: Served) -> dict[str, Any]:
    return served.http.get("/openapi.json").json()


def declared(document: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    return document["paths"][path][method.lower()]["responses"]


def test_every_error_answer_has_the_error_body(document: dict[str, Any]) -> None:
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            for code, response in operation["responses"].items():
                if code.startswith(("4", "5")) and code not in ("403", "413") \
                        and "content" in response:
                    assert response["content"] == ERROR_BODY, (method, path, code)


@pytest.mark.parametrize(("method", "path", "documented", "body", "code"), [
    ("GET", "/api/sessions/nope", "/api/sessions/{session_id}", None, 404),
    ("GET", "/api/sessions/..hidden", "/api/sessions/{session_id}", None, 400),
    ("GET", "/api/sessions/nope/download", "/api/sessions/{session_id}/download", None, 404),
    ("DELETE", "/api/sessions/nope", "/api/sessions/{session_id}", None, 404),
    ("POST", "/api/sessions/nope/resim", "/api/sessions/{session_id}/resim", {"set": []}, 404),
    ("POST", "/api/replay/play", "/api/replay/play", None, 409),
    ("POST", "/api/replay/seek", "/api/replay/seek", {"timeline_s": 1.0}, 409),
    ("GET", "/api/replay/trace", "/api/replay/trace", None, 409),
    ("POST", "/api/replay/start", "/api/replay/start", {"session": "nope"}, 404),
    ("POST", "/api/replay/start", "/api/replay/start", {"session": "a/b"}, 400),
    ("POST", "/api/recording/stop", "/api/recording/stop", None, 409),
    ("POST", "/api/master/preset", "/api/master/preset", {"name": "nope"}, 422),
    ("PUT", "/api/params", "/api/params", {"beta_mN": -1.0}, 422),
])
def test_the_answer_is_declared(served: Served, document: dict[str, Any], method: str,
                                path: str, documented: str, body: Any, code: int) -> None:
    answer = served.http.request(method, path, json=body, headers=BEARER)
    assert answer.status_code == code, answer.text
    assert str(code) in declared(document, method, documented)
    assert isinstance(answer.json()["detail"], str | list)


def test_a_method_no_route_takes_is_405(served: Served) -> None:
    for method, path in (("PUT", "/api/stats"), ("DELETE", "/api/estop"),
                         ("PATCH", "/api/params")):
        answer = served.http.request(method, path, headers={"X-RCM-Request": "0"})
        assert answer.status_code == 405, (method, path, answer.text)
    # A change a route takes is still checked first.
    assert served.http.post("/api/estop", headers={"X-RCM-Request": "0"}).status_code == 403


def test_what_the_schema_calls_valid_is_taken(served: Served, document: dict[str, Any]
                                             ) -> None:
    schemas = document["components"]["schemas"]
    # The presets this console has, by name.
    names = schemas["PlayPresetBody"]["properties"]["name"]["enum"]
    assert names == list(served.console.loop.presets)
    # An axis: any with one component of at least 1e-6 in magnitude.
    assert schemas["RotateEyeBody"]["properties"]["axis"]["contains"]
    small = served.http.post("/api/eye-rotation", headers=BEARER,
                             json={"angle_rad": 0.0, "axis": [0.0, -2e-6, 1e-9]})
    assert small.status_code == 200, small.text
    tiny = served.http.post("/api/eye-rotation", headers=BEARER,
                            json={"angle_rad": 0.0, "axis": [9e-7, 9e-7, 9e-7]})
    assert tiny.status_code == 422
    # A change of nothing changes nothing (and records no event).
    before = served.http.get("/api/params").json()
    for body in ({}, {"beta_mN": None}):
        answer = served.http.put("/api/params", json=body, headers=BEARER)
        assert answer.status_code == 200 and answer.json()["params"] == before


def test_no_token_is_401_while_wrong_ones_are_refused(tmp_path: Path) -> None:
    with served_console(tmp_path) as served:
        for guess in range(MAX_WRONG_TOKENS):
            served.http.post("/api/pause", headers={"Authorization": f"Bearer g{guess}"})
        wrong = served.http.post("/api/pause", headers={"Authorization": "Bearer g"})
        assert wrong.status_code == 429
        missing = served.http.post("/api/pause")
        assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
