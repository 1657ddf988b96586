"""Which CPUs this process may use, one for the loop alone, and pinning to them (Linux;
elsewhere each does nothing)."""

from __future__ import annotations

import contextlib
import os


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
