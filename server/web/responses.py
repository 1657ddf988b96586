"""The API's error answers as its routes declare them in the OpenAPI document.

Every error body is {"detail": ...}: a sentence, or, for a body that failed validation,
the list of its problems. A route states its own answers with `responses=errors(...)`;
`document_errors(app)` adds what every route with a body can answer (400, 422) and
gives every 422 the error body above (FastAPI's default says a list only).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError

ERROR_MEANINGS = {
    400: "the body is not JSON, or a session id or re-simulation override is not valid",
    401: "the operator token is missing or wrong",
    404: "no such session",
    409: "not possible now; the detail says why (a replay on or off, a recording on or "
         "off, a re-simulation running, a session being opened or recorded, a robot "
         "plant)",
    422: "a value of the wrong type or out of range, or a session file that cannot be "
         "read",
    429: "too many wrong operator tokens from this address; see Retry-After",
    500: "the recording cannot be written",
    503: "the control loop or the re-simulation process did not answer",
}

ERROR_BODY: dict[str, Any] = {"application/json": {"schema": {
    "type": "object", "required": ["detail"],
    "properties": {"detail": {"anyOf": [{"type": "string"}, {"type": "array"}]}}}}}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """A route's `responses=`: the error answers `codes`, each with its meaning."""
    return {code: {"description": ERROR_MEANINGS[code], "content": ERROR_BODY}
            for code in codes}


def amend_openapi(app: FastAPI, amend: Callable[[dict[str, Any]], None]) -> None:
    """Have `amend` change the app's OpenAPI schema once, when it is first built (after
    the amendments installed before it)."""
    build_schema = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build_schema()
            amend(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def document_errors(app: FastAPI) -> None:
    """Declare, in the app's OpenAPI schema, 400 and 422 on every operation with a body
    (FastAPI answers them before the route runs) and the error body on every 422."""
    def amend(schema: dict[str, Any]) -> None:
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                responses = operation.setdefault("responses", {})
                if "requestBody" in operation:
                    for code in (400, 422):
                        responses.setdefault(str(code), errors(code)[code])
                if "422" in responses:
                    responses["422"] = errors(422)[422]

    amend_openapi(app, amend)


# A 422 names at most this many problems, each location part cut to this length: the
# answer never echoes the input (pydantic's errors carry it, and a key's name is input).
MAX_VALIDATION_ERRORS = 20


MAX_LOCATION_CHARS = 64


def validation_detail(exc: RequestValidationError) -> list[dict[str, Any]]:
    """What was wrong with a request, without the input: location, message, type."""
    return [{"loc": [part if isinstance(part, int) else str(part)[:MAX_LOCATION_CHARS]
                     for part in error.get("loc", ())],
             "msg": str(error.get("msg", ""))[:200], "type": str(error.get("type", ""))}
            for error in exc.errors()[:MAX_VALIDATION_ERRORS]]
