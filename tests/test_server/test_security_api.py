"""The HTTP API with an operator token: every change needs `Authorization: Bearer
TOKEN` (401 without, before anything is applied), reads and the emergency stop are
open, the OpenAPI schema says which is which, and the token is compared in constant
time and never logged. Against a console served in this process."""

from __future__ import annotations

import logging
import re
import socket
from collections.abc import Iterator
from typing import Any

import pytest
from starlette.requests import HTTPConnection
from support.console import BEARER, TOKEN, Served, served_console

from controller.requests import EStopReset
from server.web.auth import (
    MAX_WRONG_TOKENS,
    OPEN_TO_EVERYONE,
    SAFE_METHODS,
    WRONG_TOKEN_WINDOW_S,
    OperatorAccess,
    OperatorToken,
    TokenAttempts,
    TokenError,
    client_address,
    is_loopback_host,
    needs_token,
    token_from_options,
)

# A value for each path parameter, so that every route can be called.
PATH_VALUES = {"session_id": "20240101-000000"}


@pytest.fixture
def events(served: Served) -> Iterator[list[str]]:
    seen: list[str] = []

    def listener(kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        seen.append(kind)

    served.console.loop.add_event_listener(listener)
    yield seen
    served.console.loop.remove_event_listener(listener)
    served.console.loop.request(EStopReset(source="test")).result(5)


def routes(served: Served) -> list[tuple[str, str]]:
    """(method, path template) of every HTTP operation in the app's OpenAPI schema."""
    schema = served.http.get("/openapi.json").json()
    return [(method.upper(), path) for path, operations in schema["paths"].items()
            for method in operations]


def concrete(path: str) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: PATH_VALUES[m.group(1)], path)


# ---- the token and the policy ------------------------------------------------------

def test_token_rules_and_its_value_never_shows() -> None:
    token = OperatorToken(TOKEN)
    assert token.matches(TOKEN) and not token.matches(TOKEN + "x")
    assert not token.matches(None) and not token.matches("") and not token.matches("é")
    assert TOKEN not in repr(token) and TOKEN not in str(token) and TOKEN not in f"{token}"
    for bad in ("short", "has a space", "tab\there-long", "x" * 257, "naïve-token-1"):
        with pytest.raises(TokenError):
            OperatorToken(bad)


def test_token_from_the_command_line_or_the_environment() -> None:
    env = {"RCM_CONSOLE_TOKEN": "from-the-environment"}
    assert token_from_options(None, {}) is None
    assert token_from_options(None, {"RCM_CONSOLE_TOKEN": ""}) is None
    assert token_from_options(None, env).matches("from-the-environment")  # type: ignore[union-attr]
    assert token_from_options("from-the-command-line", env).matches(  # type: ignore[union-attr]
        "from-the-command-line")


@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("127.1.2.3", True), ("localhost", True), ("::1", True),
    ("[::1]", True), ("0.0.0.0", False), ("::", False), ("", False),
    ("192.168.1.20", False), ("console.lab", False)])
def test_which_addresses_count_as_this_machine_only(host: str, loopback: bool) -> None:
    assert is_loopback_host(host) is loopback


def test_authorization_header_forms() -> None:
    access = OperatorAccess(OperatorToken(TOKEN))
    assert access.required
    assert access.allows_header(f"Bearer {TOKEN}")
    assert access.allows_header(f"bearer  {TOKEN} ")
    for header in (None, "", TOKEN, f"Basic {TOKEN}", f"Bearer {TOKEN}x", "Bearer",
                   f"Bearer{TOKEN}"):
        assert not access.allows_header(header), header
    assert OperatorAccess(None).allows_header(None)


def test_only_reads_and_the_estop_are_open() -> None:
    assert not needs_token("GET", "/api/params") and not needs_token("head", "/api/state")
    assert not needs_token("POST", "/api/estop")
    for method, path in (("PUT", "/api/params"), ("POST", "/api/estop/reset"),
                         ("DELETE", "/api/sessions/{session_id}"),
                         ("POST", "/api/recording/start")):
        assert needs_token(method, path)


# ---- the running console -----------------------------------------------------------

def test_a_parameter_change_needs_the_token(served: Served, events: list[str]) -> None:
    before = served.http.get("/api/params").json()
    for headers in ({}, {"Authorization": "Bearer wrong-token-000"},
                    {"Authorization": f"Basic {TOKEN}"}):
        response = served.http.put("/api/params", json={"beta_mN": 77.0}, headers=headers)
        assert response.status_code == 401, headers
        assert response.headers["www-authenticate"] == "Bearer"
        assert "Authorization: Bearer" in response.json()["detail"]
    assert served.http.get("/api/params").json() == before and events == []

    response = served.http.put("/api/params", json={"beta_mN": 77.0}, headers=BEARER)
    assert response.status_code == 200, response.text
    assert served.http.get("/api/params").json()["beta_mN"] == 77.0
    assert events == ["params"]
    served.http.put("/api/params", json={"beta_mN": before["beta_mN"]}, headers=BEARER)


def test_every_change_answers_401_without_the_token_and_changes_nothing(
        served: Served, events: list[str]) -> None:
    changes = [(m, p) for m, p in routes(served) if needs_token(m, p)]
    # The console's own, the sessions' and the replay's changes are all there.
    paths = {p for _, p in changes}
    assert {"/api/params", "/api/master", "/api/eye-rotation", "/api/estop/reset",
            "/api/reset", "/api/recording/start", "/api/recording/stop",
            "/api/sessions/{session_id}", "/api/replay/start"} <= paths
    state_before = served.http.get("/api/state").json()
    for method, path in changes:
        # A valid-looking body and an invalid one: the token is checked first.
        for body in ({}, {"beta_mN": 50.0, "theta1_rad_s": 0.1}, {"nonsense": [1, 2]}):
            response = served.http.request(method, concrete(path), json=body)
            assert response.status_code == 401, (method, path, body, response.text)
    assert events == []
    assert not served.console.recording.recording
    state_after = served.http.get("/api/state").json()
    for key in ("params", "estop", "paused", "master_command", "preset"):
        assert state_after[key] == state_before[key], key


def test_reads_the_stream_and_the_estop_are_open_to_viewers(
        served: Served, events: list[str]) -> None:
    for method, path in routes(served):
        if method in SAFE_METHODS and "{" not in path:
            response = served.http.request(method, path)
            assert response.status_code != 401, path
            assert response.status_code < 500, (path, response.text)
    assert served.http.get("/").status_code == 200
    assert served.http.get("/viser/").status_code == 200

    response = served.http.post("/api/estop")
    assert response.status_code == 200 and served.http.get("/api/state").json()["estop"]
    assert served.http.post("/api/estop/reset").status_code == 401
    assert served.http.post("/api/estop/reset", headers=BEARER).status_code == 200
    assert events == ["estop", "estop-reset"]


def test_operator_endpoint_tells_the_page_whether_its_token_works(served: Served) -> None:
    assert served.http.get("/api/operator").json() == {"token_required": True,
                                                       "operator": False}
    assert served.http.get("/api/operator", headers=BEARER).json() == {
        "token_required": True, "operator": True}
    assert served.http.get("/api/info").json()["operator_token_required"] is True


def test_openapi_marks_exactly_the_changes_as_needing_the_token(served: Served) -> None:
    schema = served.http.get("/openapi.json").json()
    scheme = schema["components"]["securitySchemes"]["operatorToken"]
    assert scheme == {**scheme, "type": "http", "scheme": "bearer"}
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            secured = operation.get("security") == [{"operatorToken": []}]
            assert secured == needs_token(method, path), (method, path)
            assert secured == ("401" in operation["responses"]), (method, path)
    assert ("POST", "/api/estop") in OPEN_TO_EVERYONE
    assert "security" not in schema["paths"]["/api/estop"]["post"]


def test_the_token_is_never_logged(served: Served, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    served.http.put("/api/params", json={"beta_mN": 90.0},
                    headers={"Authorization": f"Bearer {TOKEN}-wrong"})
    served.http.put("/api/params", json={"beta_mN": 90.0}, headers=BEARER)
    served.http.put("/api/params", json={"beta_mN": served.console.scenario.controller.beta_mN},
                    headers=BEARER)
    assert TOKEN not in caplog.text
    assert all(TOKEN not in str(record.args) for record in caplog.records)


def test_without_a_token_everything_is_open(tmp_path: Any) -> None:
    with served_console(tmp_path, token=None) as served:
        assert served.http.put("/api/params", json={"beta_mN": 60.0}).status_code == 200
        assert served.http.get("/api/operator").json() == {"token_required": False,
                                                           "operator": True}


# ---- token guessing ----------------------------------------------------------------

def test_token_attempts_are_counted_per_client_in_a_window() -> None:
    now = [0.0]
    attempts = TokenAttempts(limit=3, window_s=60.0, clock=lambda: now[0])
    for second in (0.0, 10.0, 20.0):
        now[0] = second
        assert attempts.retry_after_s("10.0.0.1") is None
        attempts.failed("10.0.0.1")
    assert attempts.retry_after_s("10.0.0.1") == pytest.approx(40.0)
    assert attempts.retry_after_s("10.0.0.2") is None  # another client
    now[0] = 60.0  # the first failure left the window
    assert attempts.retry_after_s("10.0.0.1") is None
    attempts.failed("10.0.0.1")
    assert attempts.retry_after_s("10.0.0.1") == pytest.approx(10.0)


def test_guessing_the_token_gets_429_with_retry_after(tmp_path: Any) -> None:
    with served_console(tmp_path) as served:
        for guess in range(MAX_WRONG_TOKENS):
            response = served.http.put("/api/params", json={"beta_mN": 70.0},
                                       headers={"Authorization": f"Bearer guess-{guess:04}"})
            assert response.status_code == 401, guess
        for method, path, headers in (("PUT", "/api/params", {"Authorization": "Bearer x"}),
                                      ("PUT", "/api/params", BEARER),  # even the right one
                                      ("GET", "/api/operator", BEARER)):
            response = served.http.request(method, path, json={"beta_mN": 70.0},
                                           headers=headers)
            assert response.status_code == 429, (method, path)
            assert 0 < int(response.headers["retry-after"]) <= WRONG_TOKEN_WINDOW_S
            assert "too many wrong" in response.json()["detail"]
        # No token is no guess: 401 as ever (OpenAPI's answer to a missing credential).
        assert served.http.put("/api/params", json={"beta_mN": 70.0}).status_code == 401
        # The e-stop needs no token: it stays open to that address too.
        assert served.http.post("/api/estop").status_code == 200
        assert served.http.get("/api/params").json()["beta_mN"] != 70.0


def test_a_local_guesser_cannot_pose_as_many_clients(tmp_path: Any) -> None:
    """The attack: from this machine, a new X-Forwarded-For or a new source address in
    127.0.0.0/8 at every guess counted each guess under a client of its own (12 guesses,
    12 x 401)."""
    with served_console(tmp_path) as served:
        host, port = served.url.removeprefix("http://").split(":")
        answers = []
        for guess in range(MAX_WRONG_TOKENS + 2):
            with socket.socket() as sock:
                sock.bind((f"127.0.{guess // 200}.{2 + guess % 200}", 0))
                sock.settimeout(10)
                sock.connect((host, int(port)))
                sock.sendall(f"POST /api/pause HTTP/1.1\r\nHost: {host}:{port}\r\n"
                             f"X-RCM-Request: 1\r\nX-Forwarded-For: 10.9.{guess}.1\r\n"
                             f"Authorization: Bearer guess-{guess:04}\r\n"
                             "Connection: close\r\n\r\n".encode())
                answer = b""
                while chunk := sock.recv(65536):
                    answer += chunk
            answers.append(int(answer.split(b" ")[1]))
        assert answers == [401] * MAX_WRONG_TOKENS + [429, 429], answers


@pytest.mark.parametrize(("host", "counted_as"), [
    ("127.0.0.1", "loopback"), ("127.8.9.10", "loopback"), ("::1", "loopback"),
    ("::ffff:127.0.0.2", "loopback"), ("10.0.0.5", "10.0.0.5"),
    ("2001:db8:1:2:aaaa::1", "2001:db8:1:2::/64"), ("2001:db8:1:2:bbbb::9", "2001:db8:1:2::/64"),
    ("testclient", "testclient")])
def test_wrong_tokens_are_counted_by_loopback_host_and_ipv6_64(host: str,
                                                               counted_as: str) -> None:
    connection = HTTPConnection({"type": "http", "client": (host, 1234), "headers": []})
    assert client_address(connection) == counted_as
