"""Input hardening: every request body states each value's unit and range in the
OpenAPI schema; rejected input changes nothing; and a property-based run of
schemathesis against our own OpenAPI, on loopback, finds no 5xx response and every
answer as the document declares it."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from support.cli import RunningConsole
from support.console import (
    BEARER,
    TOKEN,
    Served,
    console_http,
    wait_for,
)

from controller.scenario import load_scenario
from server.web.app import Console, create_app
from server.web.auth import SECURITY_SCHEME

SCHEMATHESIS = str(Path(sys.executable).with_name("schemathesis"))
# Bounds of the property-based run: examples per operation and phase, and a hard stop
# for the whole run (it takes about a minute on the 2-core test machine).
SCHEMATHESIS_EXAMPLES = 20
SCHEMATHESIS_TIMEOUT_S = 240
# What schemathesis checks: no 5xx, and that the answers are what the OpenAPI document
# says (statuses, content types, bodies, headers), that what it calls valid is taken and
# what it calls invalid refused, that an undeclared method gets 405, and the token.
CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
          "response_schema_conformance", "response_headers_conformance",
          "negative_data_rejection", "positive_data_acceptance", "unsupported_method",
          "missing_required_header", "ignored_auth")


def openapi_schema(tmp_path: Path, **console_options: Any) -> dict[str, Any]:
    """The console's OpenAPI schema, as served (the app is built, nothing started)."""
    console = Console(load_scenario("phantom-master-slave"), sessions_dir=tmp_path,
                      **console_options)
    return create_app(console).openapi()


def resolve(schema: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        *_, name = node["$ref"].split("/")
        node = schema["components"]["schemas"][name]
    return node


def value_problems(schema: dict[str, Any], name: str, prop: dict[str, Any]) -> list[str]:
    """What a body property's schema leaves unsaid: a description, and for numbers a
    range, for strings a set of values or a length, for arrays a length and items."""
    problems = [] if prop.get("description") else [f"{name}: no description (unit)"]
    variants = [resolve(schema, v) for v in prop.get("anyOf", [prop])]
    for variant in variants:
        kind = variant.get("type")
        if kind in ("number", "integer"):
            if not ({"minimum", "exclusiveMinimum"} & set(variant)
                    and {"maximum", "exclusiveMaximum"} & set(variant)):
                problems.append(f"{name}: a number without a range")
        elif kind == "string":
            if "enum" not in variant and "const" not in variant \
                    and "maxLength" not in variant:
                problems.append(f"{name}: a string without allowed values or a length")
        elif kind == "array":
            if "maxItems" not in variant:
                problems.append(f"{name}: an array without a length")
            for item in [*variant.get("prefixItems", []), variant.get("items", {})]:
                if item:
                    problems += value_problems(schema, f"{name}[]",
                                               {**item, "description": "item"})
    return problems


def body_problems(schema: dict[str, Any]) -> dict[str, list[str]]:
    """For each operation with a JSON body ("method path"): what its schema leaves out."""
    found: dict[str, list[str]] = {}
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            content = operation.get("requestBody", {}).get("content", {})
            if not content:
                continue
            body = resolve(schema, content["application/json"]["schema"])
            # An optional body is anyOf [the model, null].
            models = [resolve(schema, v) for v in body.get("anyOf", [body])
                      if v.get("type") != "null"]
            problems = []
            for model in models:
                if model.get("additionalProperties") is not False:
                    problems.append("unknown keys are not refused")
                for name, prop in model.get("properties", {}).items():
                    problems += value_problems(schema, name, prop)
            found[f"{method} {path}"] = problems
    return found


def test_every_request_body_states_units_and_ranges(tmp_path: Path) -> None:
    found = body_problems(openapi_schema(tmp_path))
    # The console's own bodies, the sessions' and the replay's are all there.
    assert {"put /api/params", "post /api/master", "post /api/eye-rotation",
            "post /api/master/preset", "post /api/recording/start", "post /api/replay/seek",
            "post /api/sessions/{session_id}/resim"} <= set(found)
    assert {op: problems for op, problems in found.items() if problems} == {}


def test_the_preset_names_are_the_consoles_and_none_is_no_empty_enum(
        tmp_path: Path) -> None:
    def name_schema(schema: dict[str, Any]) -> dict[str, Any]:
        return schema["components"]["schemas"]["PlayPresetBody"]["properties"]["name"]

    assert name_schema(openapi_schema(tmp_path))["enum"] == ["signal-set", "sweep"]
    without = name_schema(openapi_schema(tmp_path, presets={}))
    assert "enum" not in without and "no presets" in without["description"]


# ---- rejected input ----------------------------------------------------------------

# Bodies each endpoint must refuse (422), with the token: out of range, wrong types,
# unknown keys, non-finite numbers, half-valid combinations.
INVALID_BODIES: dict[str, list[Any]] = {
    "PUT /api/params": [
        {"beta_mN": -1.0}, {"beta_mN": 1e9}, {"c_mN": "high"}, {"l_r": [1]},
        {"strategy": "magic"}, {"airs_variant": "loud"}, {"rcm_depth_mm": 0.0},
        {"rcm_depth_mm": 100.0}, {"thetadot_max_rad_s": 5.0}, {"gain": 1.0},
        {"beta_mN": 50.0, "c_mN": -5.0}, {"beta_mN": 50.0, "unknown": 1}, [],
        "beta_mN=50", None],
    "POST /api/master": [
        {"theta1_rad_s": 0.6}, {"theta2_rad_s": -1.0}, {"insertion_mm_s": 6.0},
        {"theta1_rad_s": "fast"}, {"theta1_rad_s": 0.01, "theta3_rad_s": 0.01},
        {"theta1_rad_s": 0.01, "insertion_mm_s": 99.0}, [0.1, 0.0, 0.0]],
    "POST /api/master/preset": [{"name": ""}, {"name": "x" * 65}, {"name": 3}, {}],
    "POST /api/eye-rotation": [
        {"angle_rad": 2.0}, {"angle_rad": 0.1, "axis": [0, 0, 0]},
        {"angle_rad": 0.1, "axis": [1, 0]}, {"angle_rad": 0.1, "axis": [1, 0, 0, 0]},
        {"angle_rad": 0.1, "axis": [1e6, 0, 0]}, {"angle_rad": 0.1, "duration_s": -1},
        {"angle_rad": 0.1, "duration_s": 3600}, {"axis": [0, 1, 0]}, {}],
    "POST /api/recording/start": [{"label": 3}, {"label": "x" * 201}, {"file": "a"}],
    "POST /api/replay/start": [{}, {"session": 7}, {"session": "x", "extra": 1}],
    "POST /api/replay/speed": [{"speed": 100.0}, {"speed": 0.0}, {"speed": "fast"}, {}],
    "POST /api/replay/seek": [{"timeline_s": 1e9}, {"timeline_s": "later"}, {}],
    "POST /api/replay/resim": [{"beta_mN": -5.0}, {"strategy": "magic"}, {"l_r": 1e6}],
}
# Raw JSON with non-finite numbers (Python's parser takes NaN and Infinity).
NON_FINITE = {
    "PUT /api/params": ['{"beta_mN": NaN}', '{"l_r": Infinity}', '{"c_mN": -Infinity}'],
    "POST /api/master": ['{"theta1_rad_s": NaN}', '{"insertion_mm_s": Infinity}'],
    "POST /api/eye-rotation": ['{"angle_rad": NaN}', '{"angle_rad": 0.1, "axis": [NaN, 1, 0]}',
                               '{"angle_rad": 0.1, "duration_s": Infinity}'],
}


# Booleans are not numbers (nor strings that look like one), in every body the console
# and the recording and replay take: each of these once got through as 0, 1 or 0.1.
NOT_NUMBERS: dict[str, list[Any]] = {
    "PUT /api/params": [{"beta_mN": True}, {"c_mN": False}, {"l_r": "1"},
                        {"thetadot_max_rad_s": True}],
    "POST /api/master": [{"theta1_rad_s": True}, {"insertion_mm_s": False},
                         {"theta2_rad_s": "0.1"}],
    "POST /api/eye-rotation": [{"angle_rad": False}, {"angle_rad": True},
                               {"angle_rad": 0.1, "axis": [True, 0, 0]},
                               {"angle_rad": 0.1, "duration_s": True}],
    "POST /api/replay/speed": [{"speed": True}],
    "POST /api/replay/seek": [{"timeline_s": False}],
}
# More keys than any body has: refused before the keys are looked at one by one.
MANY_KEYS = {f"k{i}": i for i in range(5000)}


def snapshot(served: Served) -> dict[str, Any]:
    state = served.http.get("/api/state").json()
    return {key: state[key] for key in ("params", "estop", "paused", "master_command",
                                        "preset", "eye_rotation")}


def test_rejected_input_changes_nothing(served: Served) -> None:
    events: list[str] = []

    def listener(kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        events.append(kind)

    served.console.loop.add_event_listener(listener)
    try:
        before = snapshot(served)
        for route, bodies in INVALID_BODIES.items():
            method, path = route.split()
            for body in bodies:
                response = served.http.request(method, path, json=body, headers=BEARER)
                assert response.status_code == 422, (route, body, response.text)
        for route, bodies in NOT_NUMBERS.items():
            method, path = route.split()
            for body in bodies:
                response = served.http.request(method, path, json=body, headers=BEARER)
                assert response.status_code == 422, (route, body, response.text)
        for route in INVALID_BODIES:
            method, path = route.split()
            response = served.http.request(method, path, json=MANY_KEYS, headers=BEARER)
            assert response.status_code == 422, (route, response.text)
        for route, texts in NON_FINITE.items():
            method, path = route.split()
            for text in texts:
                response = served.http.request(method, path, content=text, headers={
                    **BEARER, "Content-Type": "application/json"})
                assert response.status_code == 422, (route, text, response.text)
        # Refused by the routes themselves (400, 404 or 409): not a 5xx, nothing done.
        for method, path, body in (("POST", "/api/replay/start", {"session": "../../etc"}),
                                   ("POST", "/api/replay/play", None),
                                   ("POST", "/api/recording/stop", None),
                                   ("DELETE", "/api/sessions/..%2F..%2Fetc", None)):
            response = served.http.request(method, path, json=body, headers=BEARER)
            assert 400 <= response.status_code < 500, (path, response.text)
        # A broken JSON body, and a body that is not JSON at all.
        for text in ('{"beta_mN": 5', "beta_mN=5"):
            response = served.http.put("/api/params", content=text, headers={
                **BEARER, "Content-Type": "application/json"})
            assert response.status_code == 422, text
        time.sleep(0.2)  # a few loop ticks: anything queued would have been applied
        assert events == []
        assert snapshot(served) == before
        assert not served.console.recording.recording
        assert served.http.get("/api/replay").json()["active"] is False
    finally:
        served.console.loop.remove_event_listener(listener)


# ---- schemathesis ------------------------------------------------------------------

@pytest.mark.slow
def test_schemathesis_finds_the_api_as_documented(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    # The server reads its token from the environment, schemathesis from its config
    # file's ${...}: the token is on no command line.
    monkeypatch.setenv("RCM_CONSOLE_TOKEN", TOKEN)
    sessions = tmp_path / "sessions"
    console = RunningConsole(tmp_path, "serve", "--port", "0", "--sessions-dir",
                             str(sessions))
    try:
        # One recorded session, so that the session routes are reached with a real id.
        opener = console.url.rstrip("/")
        session = record_a_session(opener)
        config = tmp_path / "schemathesis.toml"
        # The token by the document's security scheme (so that schemathesis also tries
        # requests without it or with a wrong one); the change header as documented.
        # A re-simulation override's grammar (a scenario or controller key, a value of
        # its type) is stated in prose, not in the schema: what the schema calls valid
        # there may well be refused (400, naming the key).
        config.write_text(
            f'[auth.openapi.{SECURITY_SCHEME}]\nbearer = "${{RCM_CONSOLE_TOKEN}}"\n'
            f'[parameters]\nsession_id = "{session}"\n'
            '[checks]\nenabled = false\n'
            + "".join(f"{check}.enabled = true\n" for check in CHECKS)
            + '[[operations]]\ninclude-path-regex = "/resim$"\n'
            'checks.positive_data_acceptance.enabled = false\n')
        run = subprocess.run(
            [SCHEMATHESIS, "--no-color", "--config-file", str(config), "run",
             f"{opener}/openapi.json",
             "--max-examples", str(SCHEMATHESIS_EXAMPLES), "--seed", "7",
             "--workers", "1", "--request-timeout", "20"],
            capture_output=True, text=True, timeout=SCHEMATHESIS_TIMEOUT_S, cwd=tmp_path,
            env={**os.environ, "NO_COLOR": "1"})
        summary = run.stdout[-3000:]
        print(summary)
        assert run.returncode == 0, summary + run.stderr[-2000:]
        assert "passed" in summary and "failed" not in summary.split("SUMMARY")[-1]
        assert console.get_json("/api/health")["loop_running"]
    finally:
        console.stop()
    errors = console.stderr_path.read_text()
    assert "Traceback" not in errors and "ERROR" not in errors, errors[-3000:]
    assert TOKEN not in console.stdout_path.read_text() + errors


def record_a_session(url: str) -> str:
    with console_http(url, headers=BEARER) as http:
        assert http.post("/api/recording/start", json={"label": "fuzz"}).status_code == 200
        time.sleep(0.5)
        assert http.post("/api/recording/stop").status_code == 200
        sessions = wait_for(lambda: http.get("/api/sessions").json()["sessions"], 10,
                            "the recorded session")
        return sessions[0]["id"]
