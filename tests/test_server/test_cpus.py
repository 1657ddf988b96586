"""server.runtime.cpus: a periodic process's priority (each in a process of its own, so
that the test run's own scheduling is untouched)."""

from __future__ import annotations

import multiprocessing
import os
import threading
from multiprocessing.connection import Connection

import pytest

from server.runtime.cpus import FIFO_PRIORITY, raise_priority

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"),
                                reason="Linux scheduling only")


def _policies(fifo: bool, answer: Connection) -> None:
    """Raise this process's priority, then say its policy and that of a later thread
    (or None if SCHED_FIFO is refused to this user)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        answer.send(None)
        return
    raise_priority(fifo=fifo)
    seen: list[int] = []
    later = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
    later.start()
    later.join()
    answer.send((os.sched_getscheduler(0), seen[0], os.sched_getparam(0).sched_priority))


def policies(fifo: bool) -> tuple[int, int, int]:
    spawn = multiprocessing.get_context("spawn")
    ours, theirs = spawn.Pipe()
    child = spawn.Process(target=_policies, args=(fifo, theirs))
    child.start()
    try:
        assert ours.poll(30), "the child did not answer"
        answer = ours.recv()
    finally:
        child.join(10)
    if answer is None:
        pytest.skip("this user may not use SCHED_FIFO")
    return answer


def test_fifo_applies_to_the_process_and_the_threads_it_starts_later() -> None:
    assert policies(fifo=True) == (os.SCHED_FIFO, os.SCHED_FIFO, FIFO_PRIORITY)


def test_without_fifo_the_policy_stays_the_default() -> None:
    main, later, _ = policies(fifo=False)
    assert main == later == os.SCHED_OTHER
