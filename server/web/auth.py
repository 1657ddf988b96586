"""Operator access: who may change the console, and how each way in checks it.

*Viewers* watch (every GET, the stream) and may press the emergency stop; the *operator*
changes things. Without an operator token (the default, on 127.0.0.1) everyone is the
operator; with one (`OperatorToken`), `require_operator_for_changes`, one dependency on
the whole FastAPI app, gives 401 to a change without it, `TokenAttempts` answers 429 to
an address after MAX_WRONG_TOKENS wrong ones, `document_operator_security` marks those
operations in the OpenAPI schema and `operator_router` serves GET /api/operator.
Why and how: docs/modules.md.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException
from starlette.requests import HTTPConnection

from server.web.responses import amend_openapi, errors

log = logging.getLogger(__name__)

TOKEN_ENV = "RCM_CONSOLE_TOKEN"
MIN_TOKEN_CHARS = 8
MAX_TOKEN_CHARS = 256

# Methods that only read: open to viewers.
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# (method, route path) of the changes that anyone who can see the console may make.
OPEN_TO_EVERYONE = frozenset({("POST", "/api/estop")})

# The OpenAPI security scheme's name.
SECURITY_SCHEME = "operatorToken"


# Wrong tokens sent over HTTP from one client address: after MAX_WRONG_TOKENS within
# WRONG_TOKEN_WINDOW_S, every request of that address that needs the token gets 429
# (with Retry-After) until the oldest of them leaves the window.
MAX_WRONG_TOKENS = 10
WRONG_TOKEN_WINDOW_S = 60.0
# Addresses remembered at most (the oldest are forgotten first).
MAX_TRACKED_CLIENTS = 4096


class TokenError(ValueError):
    """An operator token that cannot be used (too short, spaces, ...)."""


class OperatorToken:
    """The operator's secret. Its value never appears in repr, str or logs."""

    __slots__ = ("_secret",)

    def __init__(self, text: str) -> None:
        if not MIN_TOKEN_CHARS <= len(text) <= MAX_TOKEN_CHARS:
            raise TokenError(f"the operator token must be {MIN_TOKEN_CHARS} to "
                             f"{MAX_TOKEN_CHARS} characters long, got {len(text)}")
        # It travels in an HTTP header: visible ASCII only, no spaces.
        if not all("!" <= ch <= "~" for ch in text):
            raise TokenError("the operator token may use visible ASCII characters only "
                             "(no spaces)")
        self._secret = text.encode("ascii")

    def matches(self, candidate: str | None) -> bool:
        """True if candidate is the token (constant time in the candidate's content)."""
        if candidate is None:
            return False
        return hmac.compare_digest(candidate.encode("utf-8", "replace"), self._secret)

    def __repr__(self) -> str:
        return "OperatorToken(<hidden>)"

    __str__ = __repr__


def token_from_options(cli_value: str | None,
                       environ: Mapping[str, str]) -> OperatorToken | None:
    """The token from `--token`, else from RCM_CONSOLE_TOKEN; None if neither is set
    (an empty value counts as not set). Raises TokenError for an unusable token."""
    text = cli_value if cli_value else environ.get(TOKEN_ENV, "")
    return OperatorToken(text) if text else None


def is_loopback_host(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1, localhost).

    "0.0.0.0", "::" and "" listen on every interface; a host name other than localhost
    may resolve to anything: neither counts as loopback.
    """
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class TokenAttempts:
    """Wrong tokens per client address in a sliding window, to slow guessing down."""

    def __init__(self, limit: int = MAX_WRONG_TOKENS, window_s: float = WRONG_TOKEN_WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.limit = limit
        self.window_s = window_s
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[str, deque[float]] = {}

    def retry_after_s(self, client: str) -> float | None:
        """None if this client may try a token now, else how long it must wait (s)."""
        now = self._clock()
        with self._lock:
            failures = self._failures.get(client)
            if failures is None:
                return None
            while failures and now - failures[0] >= self.window_s:
                failures.popleft()
            if not failures:
                del self._failures[client]
                return None
            if len(failures) < self.limit:
                return None
            return self.window_s - (now - failures[0])

    def failed(self, client: str) -> None:
        with self._lock:
            failures = self._failures.pop(client, None) or deque(maxlen=self.limit)
            failures.append(self._clock())
            self._failures[client] = failures  # the most recent last
            while len(self._failures) > MAX_TRACKED_CLIENTS:
                del self._failures[next(iter(self._failures))]


class OperatorAccess:
    """The console's access policy: with no token, anyone may change anything; with a
    token, changes need it, and wrong tokens are counted per client (`attempts`)."""

    def __init__(self, token: OperatorToken | None = None) -> None:
        self._token = token
        self.attempts = TokenAttempts()

    @property
    def required(self) -> bool:
        return self._token is not None

    def allows_token(self, candidate: str | None) -> bool:
        return self._token is None or self._token.matches(candidate)

    def allows_header(self, authorization: str | None) -> bool:
        """Whether an `Authorization` header value carries the token (Bearer scheme)."""
        if self._token is None:
            return True
        scheme, _, credentials = (authorization or "").strip().partition(" ")
        return scheme.lower() == "bearer" and self._token.matches(credentials.strip())


OPEN_ACCESS = OperatorAccess(None)


def needs_token(method: str, route_path: str) -> bool:
    """Whether a request to this route (its path template) is a change that needs the
    operator token when one is set."""
    method = method.upper()
    return method not in SAFE_METHODS and (method, route_path) not in OPEN_TO_EVERYONE


def app_access(app: Any) -> OperatorAccess:
    """The policy installed on a FastAPI app (`app.state.operator_access`)."""
    return getattr(app.state, "operator_access", OPEN_ACCESS)


async def require_operator_for_changes(connection: HTTPConnection) -> None:
    """FastAPI dependency for the whole app: 401 for a change without the token.

    Websocket connections pass: the stream only sends, and what a browser sends to the
    3D scene is checked per browser by `PanelAccess`.
    """
    if connection.scope["type"] != "http":
        return
    route = connection.scope.get("route")
    path = getattr(route, "path", connection.url.path)
    if not needs_token(connection.scope["method"], path):
        return
    if checked_header(connection):
        return
    raise HTTPException(401, "this change needs the operator token: send the header "
                             "'Authorization: Bearer TOKEN'",
                        headers={"WWW-Authenticate": "Bearer"})


# `client_address` of every loopback address.
LOOPBACK = "loopback"


def client_address(connection: HTTPConnection) -> str:
    """What wrong tokens are counted under: the client's address, with every loopback
    address as one (any local user can send from any of 127.0.0.0/8) and an IPv6
    address by its /64 (what one host is given to choose from)."""
    host = connection.client.host if connection.client is not None else "unknown"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host
    if address.is_loopback or (isinstance(address, ipaddress.IPv6Address) and
                               address.ipv4_mapped is not None and
                               address.ipv4_mapped.is_loopback):
        return LOOPBACK
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is None:
        return str(ipaddress.ip_network(f"{address}/64", strict=False))
    return host


def checked_header(connection: HTTPConnection) -> bool:
    """Whether the request's Authorization header carries the token; 429 (HTTPException)
    for a token while its address has sent too many wrong ones, which a wrong one here
    counts. A request without a token is no attempt: it is answered 401 as ever."""
    access = app_access(connection.app)
    if not access.required:
        return True
    header = connection.headers.get("authorization")
    if header is None:
        return False
    client = client_address(connection)
    wait_s = access.attempts.retry_after_s(client)
    if wait_s is not None:
        raise HTTPException(429, f"too many wrong operator tokens from this address; try "
                                 f"again in {math.ceil(wait_s)} s",
                            headers={"Retry-After": str(math.ceil(wait_s))})
    if access.allows_header(header):
        return True
    access.attempts.failed(client)
    log.warning("wrong operator token from %s", client)
    return False


def document_operator_security(app: FastAPI) -> None:
    """Mark, in the app's OpenAPI schema, the operations that need the token."""
    def amend(schema: dict[str, Any]) -> None:
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes[SECURITY_SCHEME] = {
            "type": "http", "scheme": "bearer",
            "description": "The operator token (`rcm-console serve --token`, or the "
                           f"{TOKEN_ENV} environment variable). Needed for every change "
                           "when the console has one; reads and the emergency stop are "
                           "open to everyone."}
        for path, operations in schema.get("paths", {}).items():
            for method, operation in operations.items():
                if needs_token(method, path):
                    operation["security"] = [{SECURITY_SCHEME: []}]
                    responses = operation.setdefault("responses", {})
                    for code, response in errors(401, 429).items():
                        responses[str(code)] = response

    amend_openapi(app, amend)


def operator_router() -> APIRouter:
    """GET /api/operator: whether a token is required and whether the request's
    Authorization header carries it (the page uses this to show its token state)."""
    router = APIRouter(prefix="/api", tags=["console"])

    @router.get("/operator", summary="is a token required, and does this request carry it",
                responses=errors(429))
    def operator(connection: HTTPConnection) -> dict[str, bool]:
        return {"token_required": app_access(connection.app).required,
                "operator": checked_header(connection)}

    return router
