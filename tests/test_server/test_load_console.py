"""The console under load, on loopback, bounded in count and time: 20 stream clients,
3 headless Chromium browsers (Debian's, via Playwright) and two consumers that stop
reading (one on the stream, one on the 3D scene), against `rcm-console serve` with an
operator token. Measured from the loop's own statistics (GET /api/stats): the period's
p99 and the overruns with no clients and with all of them, and their ratio, printed.

What is asserted is behaviour, not timings (the test machine is small and shared): the
loop keeps stepping at its rate under load (a blocked loop fails this), the readers
keep getting fresh states whatever the stalled consumers do, and the server's memory
stays bounded (tests/test_server/test_load_slow_consumer.py looks at the stalled consumers closely:
drop-oldest, counted). With two or more CPUs the server runs on CPU 0 and every client
(this process, the browsers) on the others, as if the browsers were on other machines,
and the server runs ahead of unrelated processes where allowed; with one CPU they share
it and the ratio says how much the clients cost.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import websockets.sync.client as ws_client
from support.browser import (
    BROWSER_TESTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    playwright_sync,
    wait_for,
)
from support.cli import RunningConsole
from support.console import TOKEN, ViserTestClient, small_socket

pytestmark = [pytest.mark.load, *BROWSER_TESTS]

STREAM_CLIENTS = 20
BROWSERS = 3
LOAD_VIEWPORT = {"width": 640, "height": 400}
# Each measurement spans the loop's whole period ring (1000 ticks of 10 ms), so that
# its p99 is of that phase alone.
WINDOW_S = 10.5
PERIOD_MS = 10.0
# Far from any timing target: a loop that stepped less than this share of its ticks
# in a window, or had a p99 period over this many periods, is blocked, not slow.
MIN_STEP_SHARE = 0.5
BLOCKED_P99_PERIODS = 10.0
# The server's resident memory may grow by this much while loaded (browsers' scene
# state, 25 clients' buffers); without bounds, a stalled client's backlog would grow
# for as long as it stays connected.
MAX_RSS_GROWTH_MB = 150.0
SERVER_NICE = -10


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


class StreamReader:
    """One stream client reading every message on its own thread."""

    def __init__(self, ws_url: str) -> None:
        self.socket = ws_client.connect(f"{ws_url}/api/stream", open_timeout=20,
                                        proxy=None, max_queue=None)
        self.messages = 0
        self.last_step = -1
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            while not self._stop.is_set():
                message = json.loads(self.socket.recv(timeout=10))
                self.messages += 1
                self.last_step = message["step"]
        except Exception as exc:  # kept for the test; a close after stop() is expected
            if not self._stop.is_set():
                self.error = exc

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):
            self.socket.close()
        self._thread.join(5)


@contextlib.contextmanager
def cpus_for_clients(server_pids: list[int]) -> Iterator[str]:
    """Server (its process and its loop's) on CPU 0, this process (and what it starts)
    on the others, if there are two or more; and the server ahead of unrelated
    processes (nice -10) where that is allowed, since this machine is shared. Restored
    afterwards (the server exits)."""
    # Per thread on Linux: every thread the server has now (later ones inherit).
    server_threads = [int(t) for pid in server_pids for t in os.listdir(f"/proc/{pid}/task")]
    placement = []
    try:
        for thread_id in server_threads:
            os.setpriority(os.PRIO_PROCESS, thread_id, SERVER_NICE)
        placement.append(f"server at nice {SERVER_NICE}")
    except (PermissionError, ProcessLookupError):
        placement.append("server at normal priority")
    mine = os.sched_getaffinity(0)
    if len(mine) < 2:
        yield ", ".join([*placement, "server and clients share one CPU"])
        return
    first, *others = sorted(mine)
    for thread_id in server_threads:
        with contextlib.suppress(ProcessLookupError):
            os.sched_setaffinity(thread_id, {first})
    os.sched_setaffinity(0, set(others))
    try:
        yield ", ".join([*placement, f"server on CPU {first}",
                         f"clients on CPU {','.join(map(str, others))}"])
    finally:
        os.sched_setaffinity(0, mine)


def measure(console: RunningConsole, window_s: float) -> dict[str, Any]:
    """The loop's statistics over one window: p99 and p50 of the period (ms), overruns
    and steps in the window, and the fan-out counters at its end."""
    start = console.get_json("/api/stats")
    time.sleep(window_s)
    end = console.get_json("/api/stats")
    return {"p99_ms": end["period_p99_ms"], "p50_ms": end["period_p50_ms"],
            "overruns": end["overruns"] - start["overruns"],
            "steps": end["steps"] - start["steps"], "window_s": window_s,
            "rate_hz": end["rate_hz"], "end": end}


def ratio(loaded: float, idle: float) -> str:
    return f"{loaded / idle:.2f}" if idle else ("1.00" if loaded == idle else "n/a")


def check_not_blocked(phase: dict[str, Any], what: str) -> None:
    expected = phase["window_s"] * 1000.0 / PERIOD_MS
    assert phase["steps"] > MIN_STEP_SHARE * expected, (what, phase)
    assert phase["p99_ms"] < BLOCKED_P99_PERIODS * PERIOD_MS, (what, phase)


def test_twenty_stream_clients_and_three_browsers(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RCM_CONSOLE_TOKEN", TOKEN)
    # The test places the server's processes itself (below), so not --loop-cpu auto.
    console = RunningConsole(tmp_path, "serve", "--port", "0", "--loop-cpu", "none",
                             "--sessions-dir", str(tmp_path / "sessions"))
    ws_url = console.url.rstrip("/").replace("http://", "ws://")
    readers: list[StreamReader] = []
    stalled: list[Any] = []
    try:
        loop_pid = console.get_json("/api/stats")["process"]["pid"]
        with cpus_for_clients([console.process.pid, loop_pid]) as placement, \
                playwright_sync.sync_playwright() as playwright:
            time.sleep(2.0)  # past start-up
            idle = measure(console, WINDOW_S)
            rss_idle = rss_mb(console.process.pid)

            browsers = [playwright.chromium.launch(executable_path=CHROMIUM,
                                                   args=CHROMIUM_ARGS)
                        for _ in range(BROWSERS)]
            try:
                # One page at a time, each until its scene connects: three pages loading
                # viser at once on one core took minutes in a full run (each page's
                # software WebGL wants a core of its own). The pages are small: they load
                # the server, their own rendering is not what is measured.
                for count, browser in enumerate(browsers, start=1):
                    browser.new_page(viewport=LOAD_VIEWPORT).goto(console.url)
                    wait_for(lambda count=count: console.get_json("/api/health")
                             ["viser_clients"] >= count, 120, f"page {count}'s scene")
                readers = [StreamReader(ws_url) for _ in range(STREAM_CLIENTS)]
                # Two consumers that stop reading (their sockets back up; the
                # slow-consumer tests look at what the server then holds).
                stalled.append(ws_client.connect(
                    f"{ws_url}/api/stream", sock=small_socket(ws_url, 4096), proxy=None,
                    max_queue=1, ping_interval=None, compression=None))
                slow_scene = ViserTestClient(ws_url, receive_buffer_bytes=4096, max_queue=1)
                stalled.append(slow_scene)
                seen: dict[str, Any] = {}

                def everyone_connected() -> bool:
                    seen.update(console.get_json("/api/health"))
                    return seen["stream_clients"] >= STREAM_CLIENTS + BROWSERS + 1 \
                        and seen["viser_clients"] >= BROWSERS + 1
                try:
                    wait_for(everyone_connected, 120, "every client")
                except AssertionError as exc:
                    raise AssertionError(f"{exc}: health {seen}") from exc
                slow_scene.stop_reading()
                loaded = measure(console, WINDOW_S)
                rss_loaded = rss_mb(console.process.pid)
                health = console.get_json("/api/health")
                current = console.get_json("/api/state")["step"]
            finally:
                for browser in browsers:
                    browser.close()
            for reader in readers:
                reader.close()
            for connection in stalled:
                connection.close()
            wait_for(lambda: console.get_json("/api/health")["stream_clients"] == 0, 30,
                     "the clients to leave")
            idle_again = measure(console, WINDOW_S)

        # No clients: the mean of the windows before and after the load (the machine's
        # own background drifts).
        p99_idle = (idle["p99_ms"] + idle_again["p99_ms"]) / 2
        overruns_idle = (idle["overruns"] + idle_again["overruns"]) / 2
        print(f"\nload ({placement}): {STREAM_CLIENTS} stream clients, {BROWSERS} "
              f"browsers, 2 stalled consumers; {WINDOW_S:g} s windows at "
              f"{PERIOD_MS:g} ms (load average {os.getloadavg()[0]:.1f})\n"
              f"  period p99: no clients {idle['p99_ms']:.2f} / {idle_again['p99_ms']:.2f}"
              f" ms, loaded {loaded['p99_ms']:.2f} ms, ratio "
              f"{ratio(loaded['p99_ms'], p99_idle)}\n"
              f"  period p50: no clients {idle['p50_ms']:.2f} ms, loaded "
              f"{loaded['p50_ms']:.2f} ms\n"
              f"  overruns: no clients {idle['overruns']} / {idle_again['overruns']}, loaded "
              f"{loaded['overruns']}, ratio {ratio(loaded['overruns'], overruns_idle)}\n"
              f"  steps per window: no clients {idle['steps']} / {idle_again['steps']}, "
              f"loaded {loaded['steps']} (of {WINDOW_S * 1000 / PERIOD_MS:.0f})\n"
              f"  server RSS: idle {rss_idle:.0f} MB, loaded {rss_loaded:.0f} MB\n"
              f"  stream: {loaded['end']['stream']}\n"
              f"  loop buffers dropped: {loaded['end']['dropped']}")

        check_not_blocked(idle, "idle")
        check_not_blocked(loaded, "loaded")
        check_not_blocked(idle_again, "idle again")
        assert health["loop_running"]
        # Every reader got fresh states all along, and none failed.
        for reader in readers:
            assert reader.error is None, reader.error
            assert reader.messages > WINDOW_S * 20, reader.messages  # >= 20 Hz of 50
            assert current - reader.last_step < 200, (current, reader.last_step)
        assert rss_loaded - rss_idle < MAX_RSS_GROWTH_MB
    finally:
        for reader in readers:
            reader.close()
        for connection in stalled:
            with contextlib.suppress(Exception):
                connection.close()
        console.stop()
    errors = console.stderr_path.read_text()
    assert "Traceback" not in errors, errors[-3000:]
