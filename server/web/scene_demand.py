"""How often the 3D scene's poses are worth sending: the pages' 3D view modes.

Each console page says on its state stream how its browser draws the 3D view (the scene
frame's pacer, `rcmScenePacing`: live, light or off); `SceneDemand` keeps what every open
stream said and gives the rate the scene's poses need (`pose_rate_hz`). Why:
docs/modules.md, "The 3D view in a software-rendered browser".
"""

from __future__ import annotations

import itertools
import json
import threading
from typing import Any

SCENE_MODES = ("live", "light", "off")
# The pose rates the scene sends when no page draws live (Hz): light pages draw 2 frames
# a second (scene_pacing.js LIGHT_FPS), each then at most a fifth of a second old; a
# page that draws nothing still gets the scene once a second, so that it is current
# within a second of turning its 3D view back on.
LIGHT_POSE_RATE_HZ = 5.0
OFF_POSE_RATE_HZ = 1.0
# The one message a page sends on its stream, at most this long (bytes).
MAX_SCENE_MESSAGE_BYTES = 64


def scene_mode_of(text: str) -> str:
    """The mode in a page's stream message {"scene_mode": MODE}; ValueError otherwise."""
    if len(text.encode()) > MAX_SCENE_MESSAGE_BYTES:
        raise ValueError(f"a stream message must be at most {MAX_SCENE_MESSAGE_BYTES} bytes")
    try:
        message: Any = json.loads(text)
    except json.JSONDecodeError:
        message = None
    if not isinstance(message, dict) or set(message) != {"scene_mode"} or \
            message["scene_mode"] not in SCENE_MODES:
        raise ValueError(f'a stream message must be {{"scene_mode": one of {SCENE_MODES}}}')
    return str(message["scene_mode"])


class SceneDemand:
    """The 3D view modes of the open streams (thread-safe): each stream `join`s, may
    `say` its mode any number of times, and `leave`s."""

    def __init__(self) -> None:
        self._modes: dict[int, str | None] = {}  # stream -> its mode (None: not said)
        self._ids = itertools.count()
        self._lock = threading.Lock()

    def join(self) -> int:
        """A new stream, which has said nothing yet; its token."""
        with self._lock:
            token = next(self._ids)
            self._modes[token] = None
            return token

    def say(self, token: int, mode: str) -> None:
        if mode not in SCENE_MODES:
            raise ValueError(f"3D view mode must be one of {SCENE_MODES}, got {mode!r}")
        with self._lock:
            if token in self._modes:
                self._modes[token] = mode

    def leave(self, token: int) -> None:
        with self._lock:
            self._modes.pop(token, None)

    def pose_rate_hz(self, full_hz: float, scene_clients: int) -> float:
        """full_hz while any stream draws live or has not said, or while the scene has
        more clients than the streams that said they draw less (a scene without its
        console page is drawn live); else LIGHT_POSE_RATE_HZ while any page draws
        light, OFF_POSE_RATE_HZ when none draws (never above full_hz)."""
        with self._lock:
            modes = list(self._modes.values())
        if not modes or any(m in (None, "live") for m in modes) or scene_clients > len(modes):
            return full_hz
        return min(full_hz, LIGHT_POSE_RATE_HZ if "light" in modes else OFF_POSE_RATE_HZ)
