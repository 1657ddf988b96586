"""viser's websocket protocol as its browser client speaks it, for viewers without a
browser: the benchmark's viewers and the tests' headless viser clients.

A client opens `ws://HOST:PORT/viser` with the subprotocol `viser-v{version}` and is
counted (sent the scene, allowed to change the GUI) once it has sent its camera; the
server then sends frames of several messages each.
"""

from __future__ import annotations

from typing import Any

import msgspec
import viser
import zstandard
from viser._messages import Message, ViewerCameraMessage

SUBPROTOCOL = f"viser-v{viser.__version__}"

# A camera as a browser sends it first (mm, looking at the origin from above and aside).
CAMERA = ViewerCameraMessage(
    wxyz=(1.0, 0.0, 0.0, 0.0), position=(30.0, -40.0, 20.0), fov=1.0, near=0.5,
    far=5000.0, image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0),
    up_direction=(0.0, 0.0, 1.0))


def encode(message: Message) -> bytes:
    """A client-to-server viser message as viser's client sends it (plain msgpack)."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server-to-client viser frame: two little-endian uint64 sizes,
    the zstd-compressed msgpack, then raw binary buffers (viser/infra/_infra.py)."""
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + compressed],
                                                    max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])
