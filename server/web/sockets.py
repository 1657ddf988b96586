"""What the console's websocket routes share: a sender that takes uvicorn's own close
for a disconnect, and the one log line for a pump that ends unexpectedly."""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable

import websockets
import websockets.asyncio.client
from fastapi import (
    WebSocket,
    WebSocketDisconnect,
)

log = logging.getLogger(__name__)


def sender(websocket: WebSocket) -> Callable[[str | bytes], Awaitable[None]]:
    """Send one message to the client; a client uvicorn has already closed (its
    keepalive ping went unanswered) ends the sender as a disconnect. uvicorn refuses a
    send after its own close with a RuntimeError, not with a disconnect."""
    async def send(message: str | bytes) -> None:
        try:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)
        except RuntimeError as exc:
            if "after sending 'websocket.close'" not in str(exc):
                raise
            raise WebSocketDisconnect(code=1011, reason="closed by the server") from exc
    return send


def log_unexpected(exc: BaseException | None, what: str) -> None:
    """A peer that goes away ends a pump with a disconnect; anything else is a bug."""
    if exc is not None and not isinstance(
            exc, WebSocketDisconnect | websockets.exceptions.ConnectionClosed | OSError):
        log.error("%s failed", what, exc_info=exc)
