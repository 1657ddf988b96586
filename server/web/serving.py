"""Serving the console's app with uvicorn: the listening socket, the settings every
server uses, and a server on a background thread (for the benchmark and the tests)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import uvicorn


def bind_listening_socket(host: str, port: int) -> socket.socket:
    """Bind HOST:PORT now so that a busy port is reported before anything starts.

    The protocol is named: asyncio turns Nagle's algorithm off (TCP_NODELAY) only on
    connections whose socket says IPPROTO_TCP, and one made with protocol 0 kept it on,
    so every answer after the first on a kept-alive connection waited for the client's
    delayed ACK: 44 ms for each e-stop a page sent, against 2 ms on a new connection."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


# uvicorn takes X-Forwarded-For from 127.0.0.1 by default, so that any local process
# could name itself a new client at every request and guess the operator token past
# its per-address limit (server/web/auth.py TokenAttempts): the console takes the address
# of the connection as it is.
PROXY_HEADERS = False
# uvicorn's HTTP parser. h11, pure Python, took about 50 us per chunk of a chunked body:
# 360 KB of 1-byte chunks from one client held the event loop, and a viewer's e-stop,
# for 3.4 s (four such clients: 7 s); httptools parses them in C.
HTTP_PARSER = "httptools"


@contextlib.contextmanager
def serving_in_thread(app: Any, sock: socket.socket, start_timeout_s: float = 20.0,
                      ws_ping_s: float = 20.0) -> Iterator[str]:
    """Serve `app` with uvicorn on the bound socket `sock` from a background thread;
    yields the base URL once uvicorn is up, and stops it (and closes `sock`) on exit.

    For an in-process console (the benchmark, the tests); `serve` runs uvicorn in the
    main thread instead, so that it handles the signals.
    """
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", http=HTTP_PARSER,
                                           proxy_headers=PROXY_HEADERS,
                                           ws_ping_interval=ws_ping_s,
                                           ws_ping_timeout=ws_ping_s))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout_s
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        if not server.started:
            raise RuntimeError("uvicorn did not start")
        host, port = sock.getsockname()[:2]
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


def console_url(host: str, port: int) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else "[::1]" if host == "::" else \
        f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/"
