"""What the console's websocket routes share: a sender that takes uvicorn's own close,
or a client that stopped reading, for a disconnect, and the one log line for a pump
that ends unexpectedly."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable

import websockets
import websockets.asyncio.client
from fastapi import (
    WebSocket,
    WebSocketDisconnect,
)

log = logging.getLogger(__name__)

# A send that waits this long (s) for the client to read is taken for a client gone.
# uvicorn's own keepalive does not end such a connection: its sans-I/O protocol (the
# default from uvicorn 0.5x) closes it after an unanswered ping with a close that waits
# for the write buffer to drain, so a client that stopped reading kept its connection
# slot, and its place in the stream's fan-out, for good.
STALLED_SEND_S = 10.0


def sender(websocket: WebSocket) -> Callable[[str | bytes], Awaitable[None]]:
    """Send one message to the client; a client uvicorn has already closed (its
    keepalive ping went unanswered), or one that has read nothing for STALLED_SEND_S,
    ends the sender as a disconnect. uvicorn refuses a send after its own close with a
    RuntimeError, not with a disconnect."""
    async def send(message: str | bytes) -> None:
        try:
            async with asyncio.timeout(STALLED_SEND_S):  # in this task, not a new one
                if isinstance(message, bytes):
                    await websocket.send_bytes(message)
                else:
                    await websocket.send_text(message)
        except TimeoutError as exc:
            raise WebSocketDisconnect(code=1011, reason="the client stopped reading") \
                from exc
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
