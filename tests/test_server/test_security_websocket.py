"""Malformed or oversized websocket messages, on the stream and on the viser proxy, end
the sender's connection only: the other clients keep receiving, and nothing changes.
Against a console served in this process (with an operator token)."""

from __future__ import annotations

import base64
import contextlib
import gc
import json
import os
import socket
from pathlib import Path
from typing import Any

import msgspec
import pytest
import websockets
import websockets.sync.client as ws_client
from support.console import Served, ViserTestClient, wait_for
from viser._messages import (
    FileTransferPart,
    FileTransferStartUpload,
    GuiUpdateMessage,
    ShareUrlRequest,
)

from server.web.browser_messages import (
    MAX_STREAM_CLIENT_MESSAGE_BYTES,
    MAX_VISER_CLIENT_MESSAGE_BYTES,
    VISER_CLIENT_BYTES_PER_S,
    ByteBudget,
)
from server.web.close_codes import (
    CLOSE_MESSAGE_TOO_BIG,
    CLOSE_POLICY_VIOLATION,
    CLOSE_UNSUPPORTED_DATA,
)
from server.web.viser_wire import encode


def stream_client(served: Served) -> Any:
    return ws_client.connect(f"{served.ws_url}/api/stream", open_timeout=10, proxy=None,
                             max_size=None)


def close_code(connection: Any) -> int | None:
    """Read until the server closes; the code it closed with."""
    try:
        while True:
            connection.recv(timeout=10)
    except websockets.exceptions.ConnectionClosed as exc:
        return None if exc.rcvd is None else exc.rcvd.code


def still_streaming(connection: Any) -> bool:
    first = json.loads(connection.recv(timeout=10))
    for _ in range(5):
        last = json.loads(connection.recv(timeout=10))
    return last["step"] > first["step"]


# ---- WS /api/stream ---------------------------------------------------------------

def test_stream_ignores_small_messages_and_refuses_large_ones(served: Served) -> None:
    with stream_client(served) as bystander, stream_client(served) as chatty, \
            stream_client(served) as flooding:
        chatty.send("hello")
        chatty.send(b"\x00\x01")
        assert still_streaming(chatty)
        flooding.send("x" * (MAX_STREAM_CLIENT_MESSAGE_BYTES + 1))
        assert close_code(flooding) == CLOSE_MESSAGE_TOO_BIG
        assert still_streaming(bystander) and still_streaming(chatty)


def raw_websocket(served: Served, path: str) -> socket.socket:
    """A websocket opened by hand, to send frames no websocket library would."""
    host, port = served.url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(4096)
    assert response.startswith(b"HTTP/1.1 101"), response[:200]
    return sock


def masked_frame(opcode: int, payload: bytes) -> bytes:
    mask = os.urandom(4)
    assert len(payload) < 126
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return bytes([0x80 | opcode, 0x80 | len(payload)]) + mask + body


def server_close_code(sock: socket.socket) -> int | None:
    """Skip data frames until the server's close frame; its code (None: just hung up)."""
    buffer = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except (ConnectionResetError, TimeoutError):
            return None
        if not chunk:
            return None
        buffer += chunk
        while len(buffer) >= 2:
            opcode, length = buffer[0] & 0x0F, buffer[1] & 0x7F
            start = 2
            if length == 126:
                length, start = int.from_bytes(buffer[2:4], "big"), 4
            elif length == 127:
                length, start = int.from_bytes(buffer[2:10], "big"), 10
            if len(buffer) < start + length:
                break
            if opcode == 0x8:
                return int.from_bytes(buffer[start:start + 2], "big")
            buffer = buffer[start + length:]


@pytest.mark.parametrize(("what", "frame"), [
    ("text that is not UTF-8", masked_frame(0x1, b"\xff\xfe\xfd")),
    ("an unknown opcode", masked_frame(0x3, b"???")),
    ("an unmasked frame", bytes([0x81, 3]) + b"abc"),
], ids=("not-utf-8", "unknown-opcode", "unmasked"))  # the masks are random: not in the ids
def test_stream_survives_broken_frames(served: Served, what: str, frame: bytes) -> None:
    with stream_client(served) as bystander:
        sock = raw_websocket(served, "/api/stream")
        try:
            sock.sendall(frame)
            code = server_close_code(sock)
            assert code in (1002, 1007, None), (what, code)  # protocol error, bad data
        finally:
            sock.close()
        assert still_streaming(bystander), what
    assert served.http.get("/api/health").json()["loop_running"]


# ---- WS /viser (the 3D scene's proxy) ----------------------------------------------

def viser_refusal(served: Served, data: bytes | str) -> int | None:
    """Send one message from a fresh viser client; the code its connection closed with."""
    client = ViserTestClient(served.ws_url)
    try:
        wait_for(lambda: client.frames > 0, 15, "the viser client's first frames")
        client.send_raw(data)
        wait_for(lambda: client.closed is not None, 10, "the refusal")
        rcvd = getattr(client.closed, "rcvd", None)
        return None if rcvd is None else rcvd.code
    finally:
        client.close()


def test_viser_proxy_refuses_what_viser_should_never_see(served: Served) -> None:
    scene = served.console.scene
    assert scene is not None
    beta = scene.panel.param_controls["beta_mN"]
    beta_before = float(beta.value)
    params_before = served.console.loop.status.params
    bystander = ViserTestClient(served.ws_url)
    try:
        wait_for(lambda: bystander.frames > 0, 15, "the bystander's frames")
        cases = {
            "text": ("not msgpack", CLOSE_UNSUPPORTED_DATA),
            "garbage bytes": (b"\xc1\xff\x00garbage", CLOSE_UNSUPPORTED_DATA),
            "unknown type": (msgspec.msgpack.encode({"type": "NoSuchMessage"}),
                             CLOSE_UNSUPPORTED_DATA),
            "missing fields": (msgspec.msgpack.encode({"type": "GuiUpdateMessage"}),
                               CLOSE_UNSUPPORTED_DATA),
            "not a map": (msgspec.msgpack.encode([1, 2, 3]), CLOSE_UNSUPPORTED_DATA),
            "a prop other than value": (msgspec.msgpack.encode(
                GuiUpdateMessage(beta._impl.uuid, {"disabled": False})
                .as_serializable_dict()), CLOSE_POLICY_VIOLATION),
            "the handle's internals": (msgspec.msgpack.encode(
                GuiUpdateMessage(beta._impl.uuid, {"props": 1, "value": 1.0})
                .as_serializable_dict()), CLOSE_POLICY_VIOLATION),
            "oversized": (b"\x00" * (MAX_VISER_CLIENT_MESSAGE_BYTES + 1),
                          CLOSE_MESSAGE_TOO_BIG),
            # Valid viser messages the console does not use.
            "a file upload": (encode(upload_start()), CLOSE_POLICY_VIOLATION),
            "a file part": (encode(upload_part(0, 1024)), CLOSE_POLICY_VIOLATION),
            "a share-URL request": (encode(ShareUrlRequest()), CLOSE_POLICY_VIOLATION),
        }
        for what, (data, code) in cases.items():
            frames_before = bystander.frames
            assert viser_refusal(served, data) == code, what
            wait_for(lambda frames=frames_before: bystander.frames > frames, 10,
                     f"the bystander's frames after {what}")
        assert bystander.closed is None
        assert float(beta.value) == beta_before and not beta.disabled
        assert served.console.loop.status.params == params_before
        assert served.http.get("/api/health").json()["viser_clients"] >= 1
    finally:
        bystander.close()


def upload_start() -> FileTransferStartUpload:
    return FileTransferStartUpload("any-input", "transfer-1", "big.bin",
                                   "application/octet-stream", 800, 800 * 1024 * 1024)


def upload_part(index: int, size: int) -> FileTransferPart:
    return FileTransferPart("any-input", "transfer-1", index, b"\x00" * size)


def rss_bytes() -> int:
    """This process's resident memory (the console is served in it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_file_uploads_through_the_proxy_close_the_connection_and_hold_no_memory(
        served: Served) -> None:
    """The attack: a viewer's upload of 800 parts of 1 MiB took the server from 212 MB
    to 1 GB. Now each upload ends its connection at its first message."""
    gc.collect()
    before = rss_bytes()
    part_bytes = MAX_VISER_CLIENT_MESSAGE_BYTES - 1024  # under the size limit
    sent = 0
    for _ in range(5):
        client = ViserTestClient(served.ws_url)
        try:
            wait_for(lambda c=client: c.frames > 0, 15, "the viser client's first frames")
            with contextlib.suppress(websockets.exceptions.ConnectionClosed):
                client.send(upload_start())
                for index in range(200):
                    client.send(upload_part(index, part_bytes))
                    sent += part_bytes
            wait_for(lambda c=client: c.closed is not None, 10, "the refusal")
            assert getattr(client.closed, "rcvd", None) is not None
            assert client.closed.rcvd.code == CLOSE_POLICY_VIOLATION  # type: ignore[union-attr]
        finally:
            client.close()
    gc.collect()
    grown = rss_bytes() - before
    assert grown < 32 * 1024 * 1024, f"RSS grew {grown / 1e6:.0f} MB ({sent / 1e6:.0f} MB sent)"
    assert served.http.get("/api/health").json()["loop_running"]


def test_a_client_over_its_byte_budget_is_closed(served: Served) -> None:
    scene = served.console.scene
    assert scene is not None
    bystander = ViserTestClient(served.ws_url)
    client = ViserTestClient(served.ws_url)
    try:
        wait_for(lambda: client.frames > 0 and bystander.frames > 0, 15, "first frames")
        # Panel values of 60 KiB (under the size limit, for no element of the panel:
        # viser drops them): five are over a second's budget.
        large = GuiUpdateMessage("no-such-element", {"value": "x" * 60 * 1024})
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            for _ in range(VISER_CLIENT_BYTES_PER_S // (60 * 1024) + 2):
                client.send(large)
        wait_for(lambda: client.closed is not None, 10, "the refusal")
        assert client.closed.rcvd.code == CLOSE_POLICY_VIOLATION  # type: ignore[union-attr]
        assert "bytes in one second" in client.closed.rcvd.reason  # type: ignore[union-attr]
        frames = bystander.frames
        wait_for(lambda: bystander.frames > frames, 10, "the bystander's frames")
        assert bystander.closed is None
    finally:
        client.close()
        bystander.close()


def test_byte_budget_counts_per_second() -> None:
    now = [0.0]
    budget = ByteBudget(1000, clock=lambda: now[0])
    assert budget.spend(600) and budget.spend(400) and not budget.spend(1)
    now[0] = 1.0
    assert budget.spend(1000) and not budget.spend(1)
