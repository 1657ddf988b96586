"""server.web.serving: the listening socket the console and the tests serve on."""

from __future__ import annotations

import asyncio
import socket

from server.web.serving import bind_listening_socket


async def nodelay_of_an_accepted_connection() -> int:
    """TCP_NODELAY of the server side of one connection, as uvicorn serves the socket
    (`loop.create_server(sock=...)`)."""
    loop = asyncio.get_running_loop()
    accepted: asyncio.Future[int] = loop.create_future()

    class Probe(asyncio.Protocol):
        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            sock = transport.get_extra_info("socket")
            accepted.set_result(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            transport.close()

    server = await loop.create_server(Probe, sock=bind_listening_socket("127.0.0.1", 0))
    async with server:
        port = server.sockets[0].getsockname()[1]
        _, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            return await asyncio.wait_for(accepted, 10)
        finally:
            writer.close()


def test_answers_are_sent_at_once_not_held_for_the_clients_ack() -> None:
    """With Nagle's algorithm on, each answer after the first on a kept-alive connection
    waited for the client's delayed ACK (44 ms per e-stop from a page)."""
    assert asyncio.run(nodelay_of_an_accepted_connection()) != 0


def test_a_busy_port_is_reported_when_binding() -> None:
    first = bind_listening_socket("127.0.0.1", 0)
    try:
        port = first.getsockname()[1]
        try:
            bind_listening_socket("127.0.0.1", port).close()
        except OSError:
            pass
        else:
            raise AssertionError("a second socket bound a port already listening")
    finally:
        first.close()
