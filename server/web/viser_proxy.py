"""viser through the console's origin: its page and assets from its internal port
(cached; the page loads the console's `scene_pacing.js` and `viser_labels.js` too), and
its websocket relayed both ways with each browser message checked first
(`server.web.browser_messages.viser_message_refusal`)."""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import logging
import urllib.error
import urllib.request
from collections.abc import Callable

import websockets
import websockets.asyncio.client
from fastapi import (
    WebSocket,
)

from server.web.browser_messages import VISER_CLIENT_BYTES_PER_S, ByteBudget, viser_message_refusal
from server.web.sockets import log_unexpected, sender
from server.web.stream import cancel_task
from server.web.viser_gate import PROXY_HEADER, asset_path

log = logging.getLogger(__name__)


# viser's client is one file (index.html); a few more entries leave room for others.
MAX_CACHED_VISER_ASSETS = 32
# Added to viser's page, first in its head (before viser's code asks for a frame or a
# WebGL context): paces the scene's frames (web_assets/scene_pacing.js).
HEAD_SCRIPT = b'<script src="/static/scene_pacing.js"></script>'
# Added at the end of its head: names the panel sliders' thumbs (viser_labels.js).
PAGE_SCRIPT = b'<script src="/static/viser_labels.js" defer></script>'


class ViserHttpProxy:
    """Fetches viser's page and assets from its internal port (cached: they are static
    files of the installed viser). Only plain paths are asked for (`asset_path`): a
    percent-encoded '?' or an empty segment would name the same file under another
    key, and each copy of its 800 KB would stay in the cache."""

    def __init__(self, port: Callable[[], int], secret: str) -> None:
        self.port = port
        self.secret = secret
        self.cache: dict[tuple[str, bool], tuple[int, bytes, dict[str, str]]] = {}
        # Never route a loopback request through an HTTP proxy from the environment.
        self.opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def fetch(self, path: str, gzip_ok: bool) -> tuple[int, bytes, dict[str, str]]:
        plain = asset_path(path)
        if plain is None:
            return 404, b"not found", {"Content-Type": "text/plain"}
        key = (plain, gzip_ok)
        if key in self.cache:
            return self.cache[key]
        page = plain in ("", "index.html")  # changed here: asked for as it is
        request = urllib.request.Request(
            f"http://127.0.0.1:{self.port()}/{plain}",
            headers={"Accept-Encoding": "gzip" if gzip_ok and not page else "identity",
                     PROXY_HEADER: self.secret})
        try:
            with self.opener.open(request, timeout=10) as response:
                status, body = response.status, response.read()
                headers = {k: v for k, v in response.headers.items()
                           if k.lower() in ("content-type", "content-encoding")}
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read(), {"Content-Type": "text/plain"}
        if page and status == 200 and b"<head>" in body and b"</head>" in body:
            body = body.replace(b"<head>", b"<head>" + HEAD_SCRIPT, 1)
            body = body.replace(b"</head>", PAGE_SCRIPT + b"</head>", 1)
            if gzip_ok:
                body = gzip.compress(body)
                headers["Content-Encoding"] = "gzip"
        if status == 200 and len(self.cache) < MAX_CACHED_VISER_ASSETS:
            self.cache[key] = (status, body, headers)
        return status, body, headers


async def proxy_viser_socket(websocket: WebSocket, port: int, secret: str) -> None:
    """Relay one browser websocket to viser's internal port, both ways, as it is (with
    the header that port takes from the proxy only, server.web.viser_gate)."""
    offered = list(websocket.scope.get("subprotocols", []))
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=offered or None,  # type: ignore[arg-type]
            additional_headers={PROXY_HEADER: secret},
            max_size=None, compression=None, proxy=None, open_timeout=10)
    except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
        await websocket.close(code=1011, reason="the 3D scene server is not reachable")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def downstream() -> None:
        send = sender(websocket)
        async for message in upstream:
            await send(message)

    refused = []
    budget = ByteBudget(VISER_CLIENT_BYTES_PER_S)

    async def upstream_pump() -> None:
        # Each browser message is checked before viser sees it (viser_message_refusal): a
        # malformed or oversized one ends this browser's connection only.
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            refusal = viser_message_refusal(message, budget)
            if refusal is not None:
                log.warning("3D scene client refused: %s", refusal.reason)
                refused.append(refusal)
                return
            await upstream.send(message["bytes"])

    tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_pump())]
    await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for task in tasks:
        log_unexpected(await cancel_task(task), "viser proxy")
    await upstream.close()
    code = upstream.close_code if upstream.close_code not in (None, 1005, 1006) else 1000
    reason = upstream.close_reason or ""
    if refused:
        code, reason = refused[0].code, refused[0].reason
    with contextlib.suppress(Exception):
        await websocket.close(code=code, reason=reason)
