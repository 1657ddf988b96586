"""A consumer that stops reading cannot make the server hold more and more for it: on
the stream it keeps one message (the newest; each one superseded is dropped and
counted), on the 3D scene viser keeps one state per scene element; the other clients
and the loop carry on. Against a console served in this process; bounded in time."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import websockets.sync.client as ws_client
from support.console import Served, ViserTestClient, served_console, small_socket, wait_for

# How long the consumers stay stalled, and how often the server is looked at meanwhile.
STALL_S = 6.0
LOOK_EVERY_S = 0.5
SMALL_RECEIVE_BUFFER = 4096


# Linux autotunes a connection's send buffer up to megabytes (tcp_wmem): a stalled
# client would take minutes to back the server up. A fixed small one (what every
# connection of this test's server inherits) shows within seconds what happens then.
SEND_BUFFER_BYTES = 16 * 1024


pytestmark = pytest.mark.load


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served_console(tmp_path_factory.mktemp("sessions"), token=None,
                        send_buffer_bytes=SEND_BUFFER_BYTES) as served:
        yield served


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def newest(connection: Any) -> dict[str, Any]:
    """The newest message a reading client has: it takes everything that arrived."""
    latest = connection.recv(timeout=5)
    with contextlib.suppress(TimeoutError):
        while True:
            latest = connection.recv(timeout=0)
    return json.loads(latest)


def test_a_stalled_stream_client_costs_one_message_and_its_drops_are_counted(
        served: Served) -> None:
    hub = served.console.hub
    url = f"{served.ws_url}/api/stream"
    # Connects, then never reads: its library takes one frame, the small socket buffers
    # fill, and the server's writes to it back up. No compression: each state is a few
    # kB on the wire, as for a browser that does not deflate.
    stalled = ws_client.connect(url, sock=small_socket(served.ws_url, SMALL_RECEIVE_BUFFER),
                                proxy=None, max_queue=1, ping_interval=None,
                                compression=None)
    reader = ws_client.connect(url, proxy=None, max_queue=None)
    try:
        wait_for(lambda: hub.clients >= 2, 10, "both clients")
        steps_before = served.console.loop.steps
        dropped, pending = [], []
        deadline = time.monotonic() + STALL_S
        while time.monotonic() < deadline:
            time.sleep(LOOK_EVERY_S)
            newest(reader)
            dropped.append(hub.client_dropped)
            # What the hub holds for its clients: one message per slot at most.
            pending.append(sum(len(s.text or "") for s in list(hub._slots)))
        latest = newest(reader)
        one_message = len(json.dumps(latest))
        print(f"\nstalled stream client: drops counted {dropped[0]} -> {dropped[-1]} in "
              f"{STALL_S:g} s; held for all clients at most {max(pending)} bytes "
              f"(one message is about {one_message})")
        # The stall is seen within the window, and from then on every superseded state
        # is dropped and counted (the hub offers about 50 a second).
        assert dropped[-1] > dropped[0] + 50
        assert max(pending) <= 2 * 2 * one_message  # two clients, one message each
        assert served.console.loop.steps - steps_before > 0.5 * STALL_S * 100
        # The reader still gets fresh states.
        assert latest["step"] > served.console.loop.latest.step - 50  # type: ignore[union-attr]
    finally:
        stalled.socket.close()
        reader.close()
    wait_for(lambda: hub.clients == 0, 10, "the clients to be gone")
    assert hub.client_dropped >= dropped[-1]  # what a client lost stays counted


def test_a_stalled_scene_client_does_not_grow_the_server(served: Served) -> None:
    viser_server = served.console.viser_server
    assert viser_server is not None
    buffer = viser_server._websock_server._broadcast_buffer
    bystander = ViserTestClient(served.ws_url)
    stalled = ViserTestClient(served.ws_url, receive_buffer_bytes=SMALL_RECEIVE_BUFFER,
                              max_queue=1)
    try:
        wait_for(lambda: served.console.viser_clients() >= 2, 15, "both viser clients")
        wait_for(lambda: stalled.frames > 0, 15, "the stalled client's first frames")
        stalled.stop_reading()
        time.sleep(1.0)  # the stall sets in
        rss_before = rss_mb()
        frames_before = bystander.frames
        held = []
        deadline = time.monotonic() + STALL_S
        while time.monotonic() < deadline:
            time.sleep(LOOK_EVERY_S)
            held.append(len(buffer.message_from_id))
        rss_growth = rss_mb() - rss_before
        print(f"\nstalled viser client: viser's shared buffer {min(held)}..{max(held)} "
              f"messages over {STALL_S:g} s, process RSS {rss_growth:+.1f} MB, bystander "
              f"{bystander.frames - frames_before} frames")
        # viser keeps the latest message per scene element: a stalled client pins no
        # backlog (a growing one would add ~30 scene updates a second).
        assert max(held) - min(held) < 30
        assert rss_growth < 20.0
        assert bystander.frames - frames_before > STALL_S * 3  # still served, if slowly
        assert bystander.closed is None
    finally:
        stalled.close()
        bystander.close()


def test_a_client_dropped_by_the_keepalive_leaves_without_an_error(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # A stalled client answers no ping: uvicorn closes it (1011) and then refuses any
    # further send with a RuntimeError, which the stream and the scene proxy take as the
    # client gone (it was logged as a server failure, with a traceback).
    with served_console(tmp_path, token=None, send_buffer_bytes=SEND_BUFFER_BYTES,
                        ws_ping_s=0.5) as served:
        hub = served.console.hub
        stream = ws_client.connect(
            f"{served.ws_url}/api/stream", sock=small_socket(served.ws_url, SMALL_RECEIVE_BUFFER),
            proxy=None, max_queue=1, ping_interval=None, compression=None)
        scene = ViserTestClient(served.ws_url, receive_buffer_bytes=SMALL_RECEIVE_BUFFER,
                                max_queue=1)
        try:
            wait_for(lambda: hub.clients >= 1 and scene.frames > 0, 15, "both clients")
            scene.stop_reading()
            # (uvicorn's keepalive, or the sender's bound on a send: STALLED_SEND_S)
            wait_for(lambda: hub.clients == 0, 30, "the keepalive to drop the stream client")
            wait_for(lambda: served.console.viser_clients() == 0, 30,
                     "the keepalive to drop the scene client")
        finally:
            stream.socket.close()
            scene.close()
    failures = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not failures, [r.getMessage() for r in failures]
