"""`ViserLoop`: calls run on viser's event loop and are waited for; and the console's
scene and panel change viser only from there (viser's message buffer sets an
`asyncio.Event` from the calling thread, which races its loop from any other)."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import polling
from support.console import TOKEN, ViserTestClient, served_console
from viser.infra._async_message_buffer import AsyncMessageBuffer

from controller.requests import RotateEye, SetMaster
from server.web.viser_loop import ViserLoop

wait_for = polling.waiter(20.0)


class _Server:
    """What `ViserLoop` needs of a viser server: its event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def get_event_loop(self) -> asyncio.AbstractEventLoop:
        return self._loop


@pytest.fixture
def loop_thread() -> Iterator[tuple[asyncio.AbstractEventLoop, threading.Thread]]:
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield loop, thread
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


def test_a_call_runs_on_the_loop_and_is_waited_for(loop_thread: Any) -> None:
    loop, thread = loop_thread
    ran_on: list[threading.Thread] = []
    assert ViserLoop(_Server(loop)).run(lambda: ran_on.append(threading.current_thread()))
    assert ran_on == [thread]


def test_a_call_on_the_loop_runs_in_place(loop_thread: Any) -> None:
    loop, _ = loop_thread
    viser_loop = ViserLoop(_Server(loop))
    order: list[str] = []

    async def on_loop() -> None:
        viser_loop.run(order.append, "inside")  # waiting for itself would deadlock
        order.append("after")

    asyncio.run_coroutine_threadsafe(on_loop(), loop).result(5)
    assert order == ["inside", "after"]


def test_the_calls_exception_reaches_the_caller(loop_thread: Any) -> None:
    loop, _ = loop_thread

    def fails() -> None:
        raise ValueError("no such handle")

    with pytest.raises(ValueError, match="no such handle"):
        ViserLoop(_Server(loop)).run(fails)


def test_a_posted_call_does_not_wait_for_a_busy_loop(loop_thread: Any,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    loop, thread = loop_thread
    viser_loop = ViserLoop(_Server(loop))
    release = threading.Event()
    loop.call_soon_threadsafe(release.wait, 5.0)  # the loop is busy until released
    ran_on: list[threading.Thread] = []
    assert viser_loop.post(lambda: ran_on.append(threading.current_thread()))
    assert ran_on == []  # handed over, not waited for
    assert viser_loop.post(lambda: 1 / 0)  # fails on the loop, logged, not raised here
    release.set()
    wait_for(lambda: ran_on == [thread] and "posted scene change failed" in caplog.text)


def test_a_closed_loop_runs_nothing() -> None:
    loop = asyncio.new_event_loop()
    loop.close()
    ran: list[int] = []
    assert not ViserLoop(_Server(loop)).run(ran.append, 1)
    assert not ViserLoop(_Server(loop)).post(ran.append, 2)
    assert ran == []


def test_the_console_changes_viser_only_on_its_loop(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    off_loop: list[str] = []
    pushes = {"count": 0}
    push = AsyncMessageBuffer.push

    def checked_push(self: AsyncMessageBuffer, message: Any) -> None:
        pushes["count"] += 1
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is not self.event_loop:
            off_loop.append(f"{type(message).__name__} from {threading.current_thread().name}")
        push(self, message)

    with served_console(tmp_path, token=TOKEN) as served:
        scene = served.console.scene
        # Messages sent while building the scene (no client connected yet) do not count.
        monkeypatch.setattr(AsyncMessageBuffer, "push", checked_push)
        # A browser: its own token widgets are added (on viser's thread pool), and what
        # it sends while locked is put back.
        browser = ViserTestClient(served.ws_url)
        wait_for(lambda: len(scene.panel.panel_access._clients) == 1, what="the browser's widgets")
        beta = scene.panel.param_controls["beta_mN"]
        browser.set_value(beta, float(beta.value) + 50.0)
        widgets = scene.panel.panel_access._clients
        unlock = widgets[next(iter(widgets))].button
        browser.set_value(unlock, True)  # no token entered: refused, the note says so
        loop = served.console.loop
        loop.request(SetMaster(0.05, 0.0, 0.2, source="test")).result(5)  # the scene moves
        start = pushes["count"]
        wait_for(lambda: pushes["count"] > start + 50, what="scene frames")
        # A refused request shows a notice (from the loop's reply thread).
        rejected = loop.request(RotateEye(0.1, (0.0, 0.0, 0.0), 1.0, source="test"))
        scene.panel._report(rejected)
        wait_for(lambda: scene.panel.notice_md.visible, what="the notice")
        # A sessions action (a viser callback thread in use): the list is re-read.
        scene.panel.sessions._session_action(scene.panel.sessions._refresh_sessions)
        loop.request(SetMaster(0.0, 0.0, 0.0, source="test")).result(5)
        browser.close()
    assert pushes["count"] > start + 50
    assert off_loop == [], off_loop[:5]
