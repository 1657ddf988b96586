"""viser's internal port answers the console's proxy only (server/web/viser_gate.py), and
the proxy asks it for plain paths only, so that its cache stays bounded. Against a
console served in this process, without a token (where a cross-site page found the
port, pressed "Reset E-stop" and hid the EMERGENCY STOP for every browser)."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest
import websockets
import websockets.sync.client as ws_client
from support.console import Served, ViserTestClient, served_console, wait_for

from server.web.viser_gate import ViserGateError, answering_only, asset_path
from server.web.viser_proxy import MAX_CACHED_VISER_ASSETS
from server.web.viser_wire import SUBPROTOCOL


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served_console(tmp_path_factory.mktemp("sessions"), token=None) as served:
        yield served


def raw_get(port: int, path: str) -> tuple[int, int]:
    """(status, body bytes) of a GET sent as is (no client-side normalisation)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                     "Connection: close\r\n\r\n".encode())
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    return int(head.split(b" ")[1]), len(body)


def test_viser_s_own_port_refuses_pages_of_other_sites_and_other_processes(
        served: Served) -> None:
    port = served.console.viser_port
    for origin in ("http://evil.example", None):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                              origin=origin, open_timeout=10, proxy=None)  # type: ignore[arg-type]
        assert refused.value.response.status_code == 403
    assert raw_get(port, "/")[0] == 403
    # Through the console, the scene still comes.
    client = ViserTestClient(served.ws_url)
    try:
        wait_for(lambda: client.frames > 0, 15, "the proxied client's frames")
        assert client.closed is None
    finally:
        client.close()


def test_the_proxy_caches_each_of_viser_s_files_once(served: Served) -> None:
    port = int(served.url.rsplit(":", 1)[1])
    status, page_bytes = raw_get(port, "/viser/")
    assert status == 200 and page_bytes > 0
    for i in range(3 * MAX_CACHED_VISER_ASSETS):
        path = f"/viser/index.html%3F{i}" if i % 2 else "/viser/" + "/" * (i + 1) + "index.html"
        assert raw_get(port, path)[0] == 404, path
    for i in range(3 * MAX_CACHED_VISER_ASSETS):  # plain names of no file: not cached
        assert raw_get(port, f"/viser/no-such-file-{i}.js")[0] == 404
    assert raw_get(port, "/viser/index.html")[0] == 200


@pytest.mark.parametrize(("path", "plain"), [
    ("", True), ("index.html", True), ("hdri/potsdamer_platz_1k.hdr", True),
    ("index.html?x", False), ("/index.html", False), ("a//b", False), ("./index.html", False),
    ("../etc/passwd", False), ("a/../b", False), (".hidden", False), ("a\\b", False),
    ("index.html#x", False), ("index.html%3F", False), ("dir/", False)])
def test_asset_paths(path: str, plain: bool) -> None:
    assert (asset_path(path) is not None) is plain


def test_the_gate_needs_viser_to_start_its_server() -> None:
    with pytest.raises(ViserGateError), answering_only("secret"):
        pass
