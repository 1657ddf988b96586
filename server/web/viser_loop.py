"""Changes to viser's scene and panel, made on viser's own event loop.

viser's message buffer wakes its senders with an `asyncio.Event` and sets it from the
calling thread as well as on its loop. From any other thread that races the loop's
waiters ("deque mutated during iteration", seen in CI from the scene updater).
`ViserLoop.run` hands a change to the loop and waits for it, `ViserLoop.post` hands it
over without waiting (for threads that must not wait: the loop process's reply thread);
code that may block (file reads, the player's lock) runs before, off the loop.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import viser

log = logging.getLogger(__name__)

# How long a change waits for viser's loop before it is given up (s). The loop only
# serialises messages; it is this slow only when the machine is starved.
RUN_TIMEOUT_S = 10.0


class ViserLoop:
    """Runs calls on the event loop of one `viser.ViserServer`."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.loop = server.get_event_loop()

    def on_loop(self) -> bool:
        """Whether the caller runs on viser's loop (a call can then run in place)."""
        try:
            return asyncio.get_running_loop() is self.loop
        except RuntimeError:
            return False

    def run(self, change: Callable[..., Any], *args: Any) -> bool:
        """`change(*args)` on viser's loop, waited for; its exception is raised here.
        False (and nothing run) if the loop is closed or did not get to it in time."""
        if self.on_loop():
            change(*args)
            return True
        done: Future[None] = Future()

        def call() -> None:
            if not done.set_running_or_notify_cancel():
                return  # given up on: too late to change anything
            try:
                change(*args)
            except BaseException as exc:  # handed to the waiting thread
                done.set_exception(exc)
            else:
                done.set_result(None)

        try:
            self.loop.call_soon_threadsafe(call)
        except RuntimeError:  # closed: the console is shutting down
            return False
        try:
            done.result(RUN_TIMEOUT_S)
        except TimeoutError:
            if done.cancel():
                log.warning("viser's event loop did not run a scene change within %g s",
                            RUN_TIMEOUT_S)
                return False
            done.result()  # it started just now: wait for it
        return True

    def post(self, change: Callable[..., Any], *args: Any) -> bool:
        """`change(*args)` on viser's loop, not waited for (its exception is logged).
        False (and nothing run) if the loop is closed."""
        def call() -> None:
            try:
                change(*args)
            except Exception:  # nobody waits for it: say so in the log
                log.exception("a posted scene change failed")

        try:
            self.loop.call_soon_threadsafe(call)
        except RuntimeError:  # closed: the console is shutting down
            return False
        return True
