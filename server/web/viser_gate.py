"""viser's internal port answers the console's own proxy only.

`answering_only(secret)` wraps the `websockets` server that viser starts while it is in
force so that every request (websocket upgrade or page) without the header
`PROXY_HEADER: secret` gets 403 before viser sees it (`ViserGateError`: viser started
none). `asset_path` is the proxy's check of a page path: plain relative names only.
Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import re
from collections.abc import Iterator
from typing import Any

import websockets.asyncio.server

# The header the console's proxy sends to viser's internal port.
PROXY_HEADER = "X-RCM-Viser-Proxy"

_PLAIN_NAME = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")


class ViserGateError(RuntimeError):
    """viser did not start its server through `websockets.asyncio.server.serve` (a
    viser other than 1.1): the gate could not be put in front of it."""


@contextlib.contextmanager
def answering_only(secret: str) -> Iterator[None]:
    """While in force, a `websockets.asyncio.server.serve` (the one viser calls when a
    ViserServer is made) refuses every request without `PROXY_HEADER: secret`.
    ViserGateError on leaving if no server was started meanwhile."""
    original = websockets.asyncio.server.serve
    started = []

    def gated_serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def check(connection: Any, request: Any) -> Any:
            offered = request.headers.get(PROXY_HEADER, "")
            if not hmac.compare_digest(offered.encode(), secret.encode()):
                return connection.respond(http.HTTPStatus.FORBIDDEN,
                                          "the 3D scene is served at the console's /viser/\n")
            return None if process_request is None else process_request(connection,
                                                                         request)

        started.append(True)
        return original(*args, process_request=check, **kwargs)

    websockets.asyncio.server.serve = gated_serve  # type: ignore[assignment]
    try:
        yield
    finally:
        websockets.asyncio.server.serve = original  # type: ignore[assignment]
    if not started:
        raise ViserGateError("viser started no websockets server the console could guard")


def asset_path(path: str) -> str | None:
    """A path under /viser/ as the proxy asks viser for it: "" (the page) or names of
    letters, digits, '_', '-' and '.' joined by '/', not starting with '.'; None for
    anything else (empty or dot segments, percent-decoded '?', '#', '%', '\\', ...)."""
    if path == "":
        return path
    if all(_PLAIN_NAME.fullmatch(part) for part in path.split("/")):
        return path
    return None
