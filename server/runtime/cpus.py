"""Which CPUs this process may use, one for the loop alone, pinning to them, and a
real-time process's priority (Linux; elsewhere each does nothing)."""

from __future__ import annotations

import contextlib
import ctypes
import os

# The nice value of a process that keeps a period (the loop's child, the fake robot).
REAL_TIME_NICE = -10
# The SCHED_FIFO priority of a process that sleeps most of each period (the fake robot;
# the loop's child when it spins little): 1-99, low (above every SCHED_OTHER thread, the
# kernel's workers included; below its interrupt and migration threads).
FIFO_PRIORITY = 10


def allowed_cpus() -> set[int]:
    """The CPUs this process may run on (empty where the system does not say)."""
    return os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()


def dedicated_cpu() -> int | None:
    """A CPU for the loop's process alone: the last one this process may use, if it may
    use two or more (Linux; None elsewhere or on one CPU)."""
    allowed = sorted(allowed_cpus())
    return allowed[-1] if len(allowed) >= 2 else None


def pin_process(cpus: set[int]) -> None:
    """Run every thread of this process, and those it starts later, on `cpus` only
    (best effort: Linux; refused or elsewhere, nothing changes)."""
    if not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc/self/task"):
        return
    for thread_id in os.listdir("/proc/self/task"):  # one thread's affinity each
        with contextlib.suppress(OSError):  # refused, or the thread has just ended
            os.sched_setaffinity(int(thread_id), cpus)


def raise_priority(fifo: bool = False, fifo_priority: int = FIFO_PRIORITY) -> None:
    """Best effort, for a process that keeps a period: nice REAL_TIME_NICE and a 1 us
    timer slack (Linux's default slack of 50 us shows in every period); fifo: also
    SCHED_FIFO at fifo_priority for the calling thread and the threads it starts later,
    for a process that sleeps most of each period, never for one that spins through it
    (it would starve its CPU). Each may be refused; nothing else changes."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, REAL_TIME_NICE)
    if fifo and hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, in ns
