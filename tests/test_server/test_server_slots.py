"""A kind of websocket connection takes at most its limit of clients at once: one more is
closed with 1013 ("try again later") and counted, the others carry on, and a slot
that frees is taken again (`server.web.slots.ConnectionSlots`)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import websockets.sync.client as ws_client
from support.console import Served, ViserTestClient, served_console, wait_for
from websockets.exceptions import ConnectionClosed

from server.web.auth import LOOPBACK
from server.web.close_codes import CLOSE_TRY_AGAIN_LATER
from server.web.slots import PER_ADDRESS_SHARE, ConnectionSlots

LIMIT = 3


def test_slots_count_and_free() -> None:
    slots = ConnectionSlots(2, "test")
    with slots.held() as first, slots.held() as second, slots.held() as third:
        assert (first, second, third) == (True, True, False)
        assert slots.used == 2 and slots.refused == 1
    assert slots.used == 0
    with slots.held() as again:
        assert again
    with pytest.raises(ValueError):
        ConnectionSlots(0, "test")


def test_one_address_takes_its_share_and_loopback_all() -> None:
    """A machine on the network cannot take every slot; the local ones share an
    address, so loopback is held only to the whole limit."""
    slots = ConnectionSlots(8, "test")
    assert slots.per_address == 8 // PER_ADDRESS_SHARE == 2
    with slots.held("192.0.2.7") as first, slots.held("192.0.2.7") as second, \
            slots.held("192.0.2.7") as third, slots.held("192.0.2.8") as other:
        assert (first, second, third, other) == (True, True, False, True)
        assert "2 from one address" in slots.refusal()
        with contextlib.ExitStack() as stack:
            local = [stack.enter_context(slots.held(LOOPBACK)) for _ in range(6)]
            assert local == [True] * 5 + [False]  # the whole limit, shared
    assert slots.used == 0 and not slots.by_address
    with slots.held("192.0.2.7") as again:
        assert again
    assert slots.refused == 2


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    with served_console(tmp_path, token=None) as served:
        served.console.stream_slots.limit = LIMIT
        served.console.viser_slots.limit = LIMIT
        yield served


def closed_code(connection: ws_client.ClientConnection) -> int | None:
    try:
        connection.recv(timeout=10)
        connection.recv(timeout=10)
    except ConnectionClosed as closed:
        return closed.rcvd.code if closed.rcvd is not None else None
    return None


def test_one_stream_client_over_the_limit_is_refused(served: Served) -> None:
    url = f"{served.ws_url}/api/stream"
    clients = [ws_client.connect(url, proxy=None) for _ in range(LIMIT)]
    try:
        for client in clients:
            client.recv(timeout=10)  # served
        extra = ws_client.connect(url, proxy=None)
        assert closed_code(extra) == CLOSE_TRY_AGAIN_LATER
        assert served.http.get("/api/stats").json()["stream"]["refused"] == 1
        clients[0].recv(timeout=10)  # the others carry on
        clients.pop().close()
        wait_for(lambda: served.console.stream_slots.used == LIMIT - 1, 10, "a free slot")
        again = ws_client.connect(url, proxy=None)
        clients.append(again)
        again.recv(timeout=10)
    finally:
        for client in clients:
            client.close()


def test_one_scene_client_over_the_limit_is_refused(served: Served) -> None:
    clients = [ViserTestClient(served.ws_url) for _ in range(LIMIT)]
    try:
        wait_for(lambda: served.console.viser_clients() >= LIMIT, 20, "the scene clients")
        try:
            extra = ViserTestClient(served.ws_url)
        except ConnectionClosed as closed:  # closed before it sent its camera
            refusal: BaseException | None = closed
        else:
            wait_for(lambda: extra.closed is not None, 10, "the refusal")
            refusal = extra.closed
            extra.close()
        assert isinstance(refusal, ConnectionClosed) and refusal.rcvd is not None
        assert refusal.rcvd.code == CLOSE_TRY_AGAIN_LATER, refusal
        assert served.http.get("/api/stats").json()["viser_refused"] == 1
        assert all(client.closed is None for client in clients)
    finally:
        for client in clients:
            client.close()
