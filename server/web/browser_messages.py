"""What browsers may send on the console's websockets: a size limit for the stream,
and for viser's proxy the message types the panel uses, within a byte budget."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from viser._messages import GuiUpdateMessage, Message, ViewerCameraMessage

from server.web.close_codes import (
    CLOSE_MESSAGE_TOO_BIG,
    CLOSE_POLICY_VIOLATION,
    CLOSE_UNSUPPORTED_DATA,
)

# Largest websocket message a browser may send. On the stream a page says only its 3D
# view mode (server.web.scene_demand; another small message is ignored); viser's client
# sends its camera and panel values, a few hundred bytes.
MAX_STREAM_CLIENT_MESSAGE_BYTES = 4 * 1024


MAX_VISER_CLIENT_MESSAGE_BYTES = 64 * 1024


# What one browser may send the 3D scene per second (a camera being dragged sends
# about 20 KB/s).
VISER_CLIENT_BYTES_PER_S = 256 * 1024


# The only messages of viser's client the console uses (viser/_messages.py): the camera
# (viser counts a client, and takes its input, once it has sent one) and panel values.
# Everything else (file uploads, share-URL requests, scene clicks, drags, renders, ...)
# is refused.
VISER_CLIENT_MESSAGES = (ViewerCameraMessage, GuiUpdateMessage)




@dataclass(frozen=True)
class Refusal:
    """Why a websocket message is refused: the close code and reason to send."""

    code: int
    reason: str


def _size(message: Mapping[str, Any]) -> tuple[bytes | None, str | None, int]:
    data, text = message.get("bytes"), message.get("text")
    size = len(data) if data is not None else len(text.encode()) if text is not None else 0
    return data, text, size


def stream_message_refusal(message: Mapping[str, Any]) -> Refusal | None:
    """A received ASGI websocket message on /api/stream: the stream takes only a page's
    3D view mode, so a small message is read (and ignored unless it is one) and a large
    one refused."""
    _, _, size = _size(message)
    if size > MAX_STREAM_CLIENT_MESSAGE_BYTES:
        return Refusal(CLOSE_MESSAGE_TOO_BIG, f"the stream takes only a page's 3D view "
                                              f"mode; message of {size} bytes refused")
    return None


class ByteBudget:
    """At most bytes_per_s bytes in each second (fixed one-second windows)."""

    def __init__(self, bytes_per_s: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.bytes_per_s = bytes_per_s
        self._clock = clock
        self._window_start_s = clock()
        self._spent = 0

    def spend(self, size: int) -> bool:
        """Count size bytes; False once this second's budget is exceeded."""
        now = self._clock()
        if now - self._window_start_s >= 1.0:
            self._window_start_s, self._spent = now, 0
        self._spent += size
        return self._spent <= self.bytes_per_s


def viser_message_refusal(message: Mapping[str, Any],
                          budget: ByteBudget | None = None) -> Refusal | None:
    """A received ASGI websocket message on the viser proxy, before it goes to viser.

    viser's client sends binary msgpack messages; refused are text, anything larger
    than MAX_VISER_CLIENT_MESSAGE_BYTES or beyond the connection's `budget`, anything
    viser cannot decode, any message but VISER_CLIENT_MESSAGES, and GUI updates of
    anything but a control's value (viser would apply them to the shared panel).
    """
    data, text, size = _size(message)
    if size > MAX_VISER_CLIENT_MESSAGE_BYTES:
        return Refusal(CLOSE_MESSAGE_TOO_BIG, f"message of {size} bytes refused")
    if budget is not None and not budget.spend(size):
        return Refusal(CLOSE_POLICY_VIOLATION, f"more than {budget.bytes_per_s} bytes "
                                               f"in one second refused")
    if data is None:
        return Refusal(CLOSE_UNSUPPORTED_DATA, "the 3D scene takes binary messages only"
                       if text is not None else "empty message")
    try:
        decoded = Message.deserialize(data)
    except Exception as exc:  # untrusted bytes: whatever viser's decoder raises on them
        return Refusal(CLOSE_UNSUPPORTED_DATA, f"malformed message ({type(exc).__name__})")
    if not isinstance(decoded, VISER_CLIENT_MESSAGES):
        return Refusal(CLOSE_POLICY_VIOLATION,
                       f"the 3D scene takes no {type(decoded).__name__}")
    if isinstance(decoded, GuiUpdateMessage) and (
            not isinstance(decoded.updates, dict) or set(decoded.updates) != {"value"}):
        return Refusal(CLOSE_POLICY_VIOLATION, "a panel update may change a value only")
    return None
