"""The stream hub: one encoder, newest-only delivery per client, a blocked client
holds up nobody."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading

import pytest

from controller.sample_buffer import SampleBuffer
from server.web.stream import StreamHub, _LatestSlot, cancel_task


def test_hub_sends_each_client_the_newest_state_and_survives_a_blocked_one() -> None:
    async def scenario() -> tuple[list[str], int, int, int]:
        buffer: SampleBuffer[int] = SampleBuffer("stream", maxlen=8)
        encoded: list[int] = []

        def encode(item: int) -> str:
            encoded.append(item)
            return f"state {item}"

        hub = StreamHub(buffer, encode, rate_hz=200.0)
        hub_task = asyncio.create_task(hub.run())
        received: list[str] = []
        never = asyncio.Event()

        async def reader_send(text: str) -> None:
            received.append(text)

        async def blocked_send(text: str) -> None:
            await never.wait()  # a socket that is never drained

        reader = asyncio.create_task(hub.serve(reader_send))
        blocked = asyncio.create_task(hub.serve(blocked_send))
        await asyncio.sleep(0.02)
        for item in range(30):
            for _ in range(3):  # several samples per hub tick: only the newest is sent
                buffer.sample(item * 3)
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)
        clients = hub.clients
        dropped = hub.client_dropped
        for task in (reader, blocked, hub_task):
            await cancel_task(task)
        return received, len(encoded), clients, dropped

    received, encodes, clients, dropped = asyncio.run(scenario())
    assert clients == 2
    numbers = [int(text.split()[1]) for text in received]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert numbers[-1] == 87  # the last sample pushed reached the reading client
    assert len(received) == encodes  # one encoding per tick, shared by all clients
    assert dropped > 0  # the blocked client's slot was superseded, not queued


def test_hub_and_serve_clean_up_a_client_whose_send_fails() -> None:
    async def scenario() -> int:
        buffer: SampleBuffer[int] = SampleBuffer("stream")
        hub = StreamHub(buffer, str, rate_hz=100.0)
        hub_task = asyncio.create_task(hub.run())

        async def failing_send(text: str) -> None:
            raise ConnectionError("gone")

        client = asyncio.create_task(hub.serve(failing_send))
        await asyncio.sleep(0.02)
        buffer.sample(1)
        with contextlib.suppress(ConnectionError):
            await asyncio.wait_for(client, 1.0)
        await cancel_task(hub_task)
        return hub.clients

    assert asyncio.run(scenario()) == 0


def test_hub_rejects_a_useless_rate() -> None:
    with pytest.raises(ValueError):
        StreamHub(SampleBuffer("s"), str, rate_hz=0.0)


def test_a_nudge_sends_the_next_sample_at_once_not_at_the_next_period() -> None:
    async def scenario() -> tuple[float, float]:
        buffer: SampleBuffer[int] = SampleBuffer("stream")
        hub = StreamHub(buffer, str, rate_hz=0.5)  # a period of 2 s
        hub_task = asyncio.create_task(hub.run())
        received = asyncio.Queue[str]()
        client = asyncio.create_task(hub.serve(received.put))
        await asyncio.sleep(0.05)
        event_loop = asyncio.get_running_loop()
        # A sample in the buffer, then a nudge from another thread (the loop's reader).
        buffer.sample(1)
        start = event_loop.time()
        await asyncio.to_thread(hub.nudge)
        assert await asyncio.wait_for(received.get(), 1.0) == "1"
        sent_in_s = event_loop.time() - start
        # A nudge ahead of its sample: the sample goes out as soon as it comes.
        await asyncio.to_thread(hub.nudge)
        await asyncio.sleep(0.05)
        buffer.sample(2)
        start = event_loop.time()
        assert await asyncio.wait_for(received.get(), 1.0) == "2"
        late_sample_in_s = event_loop.time() - start
        for task in (client, hub_task):
            await cancel_task(task)
        return sent_in_s, late_sample_in_s

    sent_in_s, late_sample_in_s = asyncio.run(scenario())
    assert sent_in_s < 1.0 and late_sample_in_s < 1.0  # not the 2 s period


def test_client_dropped_can_be_read_while_clients_come_and_go() -> None:
    # GET /api/stats reads it on a worker thread while the event loop adds and removes
    # slots: iterating the set itself raised "Set changed size during iteration" (a 500).
    hub = StreamHub(SampleBuffer("stream"), str)

    async def make_slots() -> list[_LatestSlot]:
        return [_LatestSlot() for _ in range(50)]

    slots = asyncio.run(make_slots())
    errors: list[RuntimeError] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            try:
                hub.client_dropped  # noqa: B018 - the read is the test
            except RuntimeError as exc:
                errors.append(exc)
                return

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as possible
    reader = threading.Thread(target=read)
    reader.start()
    try:
        for i in range(200_000):
            hub._slots.add(slots[i % 50])
            hub._slots.discard(slots[(i * 7) % 50])
            if errors:
                break
    finally:
        done.set()
        reader.join()
        sys.setswitchinterval(interval)
    assert errors == []
