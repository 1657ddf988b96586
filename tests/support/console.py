"""Shared helpers for the access-control, hardening and load tests (no tests here): a
console with an operator token served in this process, and a headless viser client
that speaks viser's websocket protocol through the console's /viser proxy."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import websockets.sync.client as ws_client
from viser._messages import GuiUpdateMessage, Message

from controller.scenario import load_scenario
from server.web.app import Console, create_app
from server.web.auth import OperatorAccess, OperatorToken
from server.web.guard import CHANGE_HEADERS, GuardPolicy
from server.web.serving import bind_listening_socket, serving_in_thread
from server.web.viser_wire import CAMERA, SUBPROTOCOL, decode_frame, encode
from support import polling

TOKEN = "test-operator-token-7f3a"
BEARER = {"Authorization": f"Bearer {TOKEN}"}


def console_http(url: str, timeout_s: float = 30.0,
                 headers: dict[str, str] | None = None) -> httpx.Client:
    """An HTTP client of the console at url that sends what every script must: the
    change header (server/web/guard.py CHANGE_HEADERS), plus `headers`."""
    return httpx.Client(base_url=url, timeout=timeout_s, trust_env=False,
                        headers={**CHANGE_HEADERS, **(headers or {})})


class Served:
    """A started Console behind uvicorn on a free 127.0.0.1 port."""

    def __init__(self, console: Console, url: str) -> None:
        self.console = console
        self.url = url
        self.ws_url = url.replace("http://", "ws://")
        self.http = console_http(url)


@contextlib.contextmanager
def served_console(sessions_dir: Path, token: str | None = TOKEN,
                   period_s: float = 0.01,
                   send_buffer_bytes: int | None = None,
                   guard: GuardPolicy | None = None,
                   ws_ping_s: float = 20.0) -> Iterator[Served]:
    """guard: the app's request guard (default: create_app's). ws_ping_s: uvicorn's
    websocket keepalive (ping interval, and how long it waits for the pong).

    send_buffer_bytes: a fixed kernel send buffer for every connection (they inherit
    the listening socket's), instead of Linux's autotuned one of up to megabytes, so
    that a client that stops reading backs the server up within seconds."""
    access = OperatorAccess(None if token is None else OperatorToken(token))
    console = Console(load_scenario("phantom-master-slave"), period_s=period_s,
                      sessions_dir=sessions_dir, access=access)
    console.start()
    sock = bind_listening_socket("127.0.0.1", 0)
    if send_buffer_bytes is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer_bytes)
    try:
        with serving_in_thread(create_app(console, guard=guard), sock,
                               ws_ping_s=ws_ping_s) as url:
            served = Served(console, url)
            yield served
            served.http.close()
    finally:
        console.stop()


wait_for = polling.waiter(15.0)


def small_socket(ws_url: str, receive_buffer_bytes: int) -> socket.socket:
    """A TCP connection to the server of ws_url with a small receive buffer."""
    host, port = ws_url.removeprefix("ws://").split("/")[0].split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
    sock.connect((host, int(port)))
    return sock


class ViserTestClient:
    """A browser's viser connection without the browser: it sends its camera (viser
    counts a client, and takes its GUI input, only after that) and collects every
    message the server sends it on a background thread."""

    def __init__(self, ws_url: str, receive_buffer_bytes: int | None = None,
                 max_queue: int | None = 16) -> None:
        # A small receive buffer (and queue) makes a client that stops reading back the
        # server up within a few frames (the slow-consumer tests).
        sock = None if receive_buffer_bytes is None else small_socket(ws_url,
                                                                      receive_buffer_bytes)
        self.socket = ws_client.connect(
            f"{ws_url}/viser", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
            open_timeout=10, max_size=None, proxy=None, sock=sock, max_queue=max_queue)
        self.messages: list[dict[str, Any]] = []
        self.frames = 0
        self.closed: BaseException | None = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.send(CAMERA)

    def _read(self) -> None:
        try:
            while True:
                frame = self.socket.recv()
                assert isinstance(frame, bytes)
                decoded = decode_frame(frame)
                with self._lock:
                    self.messages.extend(decoded)
                    self.frames += 1
        except Exception as exc:  # the connection ended: keep why, for the test
            self.closed = exc

    def send(self, message: Message) -> None:
        self.socket.send(encode(message))

    def send_raw(self, data: bytes | str) -> None:
        self.socket.send(data)

    def set_value(self, handle: Any, value: Any) -> None:
        """What the browser sends when its user changes (or clicks) this input."""
        self.send(GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def received(self, predicate: Callable[[dict[str, Any]], bool]) -> list[dict[str, Any]]:
        with self._lock:
            return [m for m in self.messages if predicate(m)]

    def disabled_updates(self, uuid: str) -> list[bool]:
        """The `disabled` states this client was sent for one GUI element, in order."""
        return [m["updates"]["disabled"] for m in self.received(
            lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid
            and "disabled" in m.get("updates", {}))]

    def stop_reading(self) -> None:
        """Stop taking frames, as a stalled browser would (its socket backs up)."""
        self._lock.acquire()

    def close(self) -> None:
        if self._lock.locked():
            self._lock.release()
        with contextlib.suppress(Exception):
            self.socket.close()
        self._thread.join(5)


def panel_widgets(console: Console, known: set[int]) -> Any:
    """The access widgets (server side) of the viser client that connected after the
    clients in `known` (client ids)."""
    access = console.scene.panel.panel_access  # type: ignore[union-attr]

    def new_client() -> Any:
        with access._lock:
            fresh = [cid for cid in access._clients if cid not in known]
            return access._clients[max(fresh)] if fresh else None

    return wait_for(new_client, 15, "the viser client's access widgets")


def known_clients(console: Console) -> set[int]:
    access = console.scene.panel.panel_access  # type: ignore[union-attr]
    with access._lock:
        return set(access._clients)
