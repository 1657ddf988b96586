"""Waiting in tests for something that happens on another thread or process."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str = "",
             poll_s: float = 0.05) -> Any:
    """Poll `condition` until it returns something true (returned) or timeout_s passes
    (AssertionError naming `what`)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out waiting for {what or 'a condition'}")


def waiter(default_timeout_s: float, poll_s: float = 0.05) -> Callable[..., Any]:
    """`wait_for` with a test module's own default timeout (and poll interval):
    wait(condition, timeout_s=default_timeout_s, what="")."""
    def wait(condition: Callable[[], Any], timeout_s: float = default_timeout_s,
             what: str = "") -> Any:
        return wait_for(condition, timeout_s, what, poll_s)

    return wait
