"""Requests the console takes only from itself: checks in front of every route.

`RequestGuard` is an ASGI middleware around the whole app. It refuses, before any
route runs: a Host the console does not answer to (400, against DNS rebinding); a
state-changing request (POST, PUT, PATCH, DELETE) without the header `X-RCM-Request:
1`, from another Origin or with a cross-site `Sec-Fetch-Site` (403, against pages of
other sites, which can send a form or a no-cors fetch but cannot set a header); a
websocket upgrade from another Origin (refused before it is accepted); and a body
over `max_body_bytes` (413, counted as it arrives, with or without Content-Length).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from dataclasses import dataclass
from typing import Any

from starlette.datastructures import Headers

from server.web.close_codes import CLOSE_POLICY_VIOLATION
from server.web.responses import amend_openapi

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

# The header every state-changing request must carry (its value exactly "1"). A page
# of another site can make a browser send a form post or a no-cors fetch here, but not
# with a header of its own choosing: that needs a CORS preflight, which the console
# never grants.
CHANGE_HEADER = "X-RCM-Request"
CHANGE_HEADER_VALUE = "1"
CHANGE_HEADERS = {CHANGE_HEADER: CHANGE_HEADER_VALUE}
STATE_CHANGING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# What a browser says in Sec-Fetch-Site for the console's own page ("none": typed in
# the address bar or opened from a bookmark).
SAME_SITE_FETCHES = frozenset({"same-origin", "none"})

# The host names a console answers to whatever it is bound to.
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
# Addresses that mean "every interface": not a name anyone reaches the console by.
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})

# The largest request body (every body the API takes is far smaller).
MAX_BODY_BYTES = 64 * 1024
# A refused body up to this size is read to its end (and dropped) before the 413 is
# sent, within DRAIN_TIMEOUT_S: a server that closes with a body still arriving makes
# the kernel reset the connection, and the client, still sending, reads "connection
# reset" instead of the 413. A larger body is answered at once, reset and all.
DRAIN_BYTES = 4 * MAX_BODY_BYTES
DRAIN_TIMEOUT_S = 0.5


class HostNameError(ValueError):
    """A value for --allowed-host that is not a plain host name or address."""


def host_name(host_header: str) -> str:
    """The name in a Host header, without the port, lowercase ("[::1]:8000" -> "::1")."""
    text = host_header.strip().lower()
    if text.startswith("["):
        return text[1:].partition("]")[0]
    if text.count(":") == 1:
        text = text.partition(":")[0]
    return text.removesuffix(".")


def checked_host_name(name: str) -> str:
    """An --allowed-host value as the guard compares it; HostNameError if it is not a
    bare name or address (no scheme, port, path, spaces or wildcards)."""
    text = name.strip()
    bare = text[1:-1] if text.startswith("[") and text.endswith("]") else text
    problem = None
    if not bare or any(ch in bare for ch in "/*@ ?#[]"):
        problem = "a host name or address without scheme or path"
    elif ":" in bare:
        try:
            ipaddress.IPv6Address(bare)
        except ValueError:
            problem = "a host name or address without a port"
    if problem is not None:
        raise HostNameError(f"--allowed-host must be {problem}, e.g. console.lab or "
                            f"10.0.0.5, got {name!r}")
    return bare.lower().removesuffix(".")


def allowed_host_names(bound_host: str = "127.0.0.1",
                       extra: Iterable[str] = ()) -> frozenset[str]:
    """The loopback names, the host the console is bound to (unless it is a wildcard)
    and the extra names (--allowed-host)."""
    names = {*LOOPBACK_NAMES, *(checked_host_name(n) for n in extra)}
    if bound_host not in WILDCARD_HOSTS:
        names.add(checked_host_name(bound_host))
    return frozenset(names)


def is_own_origin(origin: str, host_header: str) -> bool:
    """Whether an Origin header names the console's own origin: http(s):// and the
    request's own Host (https for a console behind a TLS proxy)."""
    scheme, sep, rest = origin.strip().lower().partition("://")
    return bool(sep) and scheme in ("http", "https") and rest == host_header.strip().lower()


def change_refusal(headers: Headers) -> str | None:
    """Why a state-changing request is refused (None: it may go on to the route)."""
    if headers.get(CHANGE_HEADER) != CHANGE_HEADER_VALUE:
        return (f"a change needs the header '{CHANGE_HEADER}: {CHANGE_HEADER_VALUE}' "
                f"(the console's page sends it; scripts must too)")
    if len(headers.getlist("origin")) > 1:
        return "a request with more than one Origin header is refused"
    origin = headers.get("origin")
    if origin is not None and not is_own_origin(origin, headers.get("host", "")):
        return "a change from a page of another origin is refused"
    fetch_site = headers.get("sec-fetch-site")
    if fetch_site is not None and fetch_site.lower() not in SAME_SITE_FETCHES:
        return f"a change from a {fetch_site} page is refused"
    return None


def upgrade_refusal(headers: Headers) -> str | None:
    """Why a websocket upgrade is refused: an Origin other than the console's own.
    Browsers always send Origin on an upgrade; a client without one is not a browser
    (a script, the benchmark's viewers) and no page can make it connect, so it passes."""
    if len(headers.getlist("origin")) > 1:
        return "a websocket with more than one Origin header is refused"
    origin = headers.get("origin")
    if origin is not None and not is_own_origin(origin, headers.get("host", "")):
        return "a websocket from a page of another origin is refused"
    return None


@dataclass(frozen=True)
class GuardPolicy:
    """allowed_hosts: names from `allowed_host_names`; max_body_bytes: the body limit."""

    allowed_hosts: frozenset[str]
    max_body_bytes: int = MAX_BODY_BYTES

    def host_refusal(self, headers: Headers) -> str | None:
        hosts = headers.getlist("host")
        if not hosts:
            return "the request has no Host header"
        if len(hosts) > 1:  # h11 refuses these itself, httptools passes them on
            return "the request has more than one Host header"
        host = hosts[0]
        if host_name(host) not in self.allowed_hosts:
            return ("this console does not answer to that Host; start it with "
                    "--allowed-host NAME for each name it is reached by")
        return None


class _BodyTooLargeError(Exception):
    """The body went over the limit while it arrived."""


class RequestGuard:
    """The ASGI middleware (see the module docstring): `app.add_middleware(RequestGuard,
    policy=GuardPolicy(...), serves=...)`. serves(scope): whether a route takes this
    method at this path; a change no route takes goes on unchecked to the router, which
    answers it 404 or 405 and runs nothing."""

    def __init__(self, app: ASGIApp, policy: GuardPolicy,
                 serves: Callable[[Scope], bool] = lambda scope: True) -> None:
        self.app = app
        self.policy = policy
        self.serves = serves

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        elif scope["type"] == "http":
            await self._http(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = Headers(scope=scope)
        status, reason = 400, self.policy.host_refusal(headers)
        if reason is None:
            status, reason = 403, upgrade_refusal(headers)
        if reason is None:
            await self.app(scope, receive, send)
            return
        log.warning("websocket %s refused: %s", scope.get("path", ""), reason)
        await receive()  # websocket.connect
        if "websocket.http.response" in scope.get("extensions", {}):
            start, body = _json_answer(status, reason)
            await send({**start, "type": "websocket.http.response.start"})
            await send({**body, "type": "websocket.http.response.body"})
        else:
            await send({"type": "websocket.close", "code": CLOSE_POLICY_VIOLATION,
                        "reason": reason})

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = Headers(scope=scope)
        status, reason = 400, self.policy.host_refusal(headers)
        if reason is None and scope["method"].upper() in STATE_CHANGING_METHODS \
                and self.serves(scope):
            status, reason = 403, change_refusal(headers)
        if reason is None:
            status, reason = 413, self._declared_size_refusal(headers)
        read_bytes = 0
        if reason is None:
            try:
                body = await self._read_body(receive)
            except _BodyTooLargeError:
                status, reason = 413, self._too_large()
                read_bytes = self.policy.max_body_bytes
            else:
                if body is not None:  # None: the client left while sending it
                    await self.app(scope, _replaying(body, receive), send)
                return
        declared = _declared_bytes(headers)
        if declared is None or declared <= DRAIN_BYTES:
            await _drain(receive, DRAIN_BYTES - read_bytes)
        if status != 413:
            log.warning("%s %s refused (%d): %s", scope["method"], scope.get("path", ""),
                        status, reason)
        start, message = _json_answer(status, reason)
        await send(start)
        await send(message)

    def _too_large(self) -> str:
        return f"request body over {self.policy.max_body_bytes} bytes refused"

    def _declared_size_refusal(self, headers: Headers) -> str | None:
        if "content-length" not in headers:
            return None
        declared = _declared_bytes(headers)
        if declared is None:
            return "the Content-Length header is not a number"
        return self._too_large() if declared > self.policy.max_body_bytes else None

    async def _read_body(self, receive: Receive) -> bytes | None:
        """The whole body, counted as its chunks arrive (a chunked body has no
        Content-Length): over the limit, reading stops. None if the client left."""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.policy.max_body_bytes:
                raise _BodyTooLargeError
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def _declared_bytes(headers: Headers) -> int | None:
    """The body's size its Content-Length declares; None if none or not a number."""
    declared = headers.get("content-length", "").strip()
    return int(declared) if declared.isdigit() else None


async def _drain(receive: Receive, budget_bytes: int) -> None:
    """Read and drop the rest of a refused body: to its end, or until `budget_bytes`
    or DRAIN_TIMEOUT_S run out, or the client leaves."""
    try:
        async with asyncio.timeout(DRAIN_TIMEOUT_S):
            while budget_bytes > 0:
                message = await receive()
                if message["type"] != "http.request" or not message.get("more_body"):
                    return
                budget_bytes -= len(message.get("body", b""))
    except TimeoutError:
        return


def _replaying(body: bytes, receive: Receive) -> Receive:
    """A receive that hands the app the body read already, then waits as `receive`
    does (for the client's disconnect)."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]

    async def replay() -> Message:
        return pending.pop() if pending else await receive()

    return replay


def _json_answer(status: int, reason: str) -> tuple[Message, Message]:
    """The start and body messages of a JSON error answer {"detail": reason}; a 413
    also closes the connection (a body over DRAIN_BYTES is not read to its end)."""
    body = json.dumps({"detail": reason}).encode()
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode())]
    if status == 413:
        headers.append((b"connection", b"close"))
    return ({"type": "http.response.start", "status": status, "headers": headers},
            {"type": "http.response.body", "body": body})


def document_request_guard(app: Any) -> None:
    """Declare, in the app's OpenAPI schema, the change header on every state-changing
    operation (prefilled, so /docs' "Try it out" sends it) and the guard's answers."""
    def amend(schema: dict[str, Any]) -> None:
        for operations in schema.get("paths", {}).values():
            for method, operation in operations.items():
                if method.upper() not in STATE_CHANGING_METHODS:
                    continue
                operation.setdefault("parameters", []).append({
                    "name": CHANGE_HEADER, "in": "header", "required": True,
                    "description": "marks a request the console's own page or a script "
                                   "made; a page of another site cannot send it",
                    "schema": {"type": "string", "enum": [CHANGE_HEADER_VALUE],
                               "default": CHANGE_HEADER_VALUE}})
                responses = operation.setdefault("responses", {})
                responses["403"] = {"description": f"no `{CHANGE_HEADER}: "
                                    f"{CHANGE_HEADER_VALUE}`, or another site's Origin"}
                responses["413"] = {"description": f"a body over {MAX_BODY_BYTES} bytes"}

    amend_openapi(app, amend)
