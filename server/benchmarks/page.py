"""The console's page in headless Chromium, as `rcm-console bench --page` measures it.

`page_responsiveness` starts `rcm-console serve` (the twin, 10 ms period) and opens the
console in Debian's Chromium, which renders WebGL in software as a machine without a
GPU does. The twin moves (a sweep preset, played again when it ends), so the scene
changes all along. For each 3D view mode of `web_assets/scene_pacing.js` it moves the
panel's beta slider by one key press, `changes` times: one latency is the time from the key's
event (its timestamp in the scene frame) to the first page frame after the stream
brought the new beta. It also reads the loop's rate from the stream and counts the
scene's drawing frames. Needs the `test` extra (Playwright) and Debian's chromium.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.web.guard import CHANGE_HEADERS

try:
    import playwright.sync_api as playwright_sync
except ImportError:  # the `test` extra is not installed: `available` says so
    playwright_sync = None

# Debian's chromium as the tests and this benchmark run it (tests.support.browser too).
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 800}
SCENE_MODES = ("live", "light", "off")
# The line `rcm-console serve` prints its URL in (tests.support.cli reads it too).
URL_PATTERN = re.compile(r"open (http://127\.0\.0\.1:\d+/)")
SLIDER_LABEL = "beta (mN)"
START_TIMEOUT_S = 60.0
SETTLE_S = 2.0       # after a mode change, before measuring
# The preset that keeps the twin (and so the scene) moving: the sweep's, as served.
MOVING_PRESET = "sweep"

BETWEEN_S = 0.25     # between two key presses

# In the scene frame: each keydown's event time (epoch ms), for the latency's start.
_KEY_TIMES = """() => { window.__rcmBenchKeys = [];
  document.addEventListener("keydown", (e) => window.__rcmBenchKeys.push(
    performance.timeOrigin + e.timeStamp), true); }"""
# In the page: when a state with another beta than the last arrives, the next frame's
# time (epoch ms).
_BETA_SHOWN = """() => { const c = window.rcmConsole; let latest = c.latest;
  window.__rcmBenchShown = [];
  Object.defineProperty(c, "latest", { get() { return latest; }, set(s) {
    if (latest && s && s.params.beta_mN !== latest.params.beta_mN) requestAnimationFrame(
      () => window.__rcmBenchShown.push(performance.timeOrigin + performance.now()));
    latest = s; } }); }"""


@dataclass(frozen=True)
class ModeResult:
    """One 3D view mode: panel change to page latencies (ms), the loop's rate meanwhile
    (Hz, from the stream) and the scene's drawing frames per second."""
    mode: str
    latencies_ms: tuple[float, ...]
    loop_rates_hz: tuple[float, ...]
    scene_frames_per_s: float

    def keys(self) -> dict[str, float | None]:
        lat = np.asarray(self.latencies_ms)
        rates = np.asarray(self.loop_rates_hz)
        return {
            f"page_change_ms_p50_{self.mode}": float(np.percentile(lat, 50)) if lat.size else None,
            f"page_change_ms_p95_{self.mode}": float(np.percentile(lat, 95)) if lat.size else None,
            f"page_change_ms_max_{self.mode}": float(lat.max()) if lat.size else None,
            f"page_loop_rate_hz_min_{self.mode}": float(rates.min()) if rates.size else None,
            f"page_loop_rate_hz_mean_{self.mode}": float(rates.mean()) if rates.size else None,
            f"page_scene_frames_per_s_{self.mode}": self.scene_frames_per_s,
        }


def available() -> str | None:
    """Why the page cannot be measured here (None: it can)."""
    if playwright_sync is None:
        return "bench --page needs Playwright (pip install -e '.[test]')"
    if not Path(CHROMIUM).exists():
        return "bench --page needs Debian's chromium (apt-get install chromium)"
    return None


@contextlib.contextmanager
def _served_console(serve_args: tuple[str, ...] = ()) -> Iterator[str]:
    """`rcm-console serve` (with `serve_args`) on a free port, sessions in a temporary
    folder; its URL."""
    with tempfile.TemporaryDirectory(prefix="rcm-bench-page-") as folder:
        out = Path(folder) / "console.out"
        with out.open("w") as stdout:
            process = subprocess.Popen(
                [sys.executable, "-m", "server.cli", "serve", "--port", "0",
                 "--sessions-dir", str(Path(folder) / "sessions"), *serve_args],
                stdout=stdout, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while (match := URL_PATTERN.search(out.read_text())) is None:
                if process.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the console did not start: {out.read_text()}")
                time.sleep(0.1)
            yield match.group(1)
        finally:
            process.terminate()
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()


def _wait(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench --page: timed out waiting for {what}")
        time.sleep(0.1)


def _api(url: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url + path.lstrip("/"), data=data, headers={
        "Content-Type": "application/json", **CHANGE_HEADERS})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(request, timeout=10) as response:
        return json.load(response)


def _keep_moving(url: str) -> None:
    """Play the sweep preset unless a preset is playing."""
    master = _api(url, "/api/master")
    if master["preset"] is None:
        name = next(n for n in master["presets"] if MOVING_PRESET in n)
        _api(url, "/api/master/preset", {"name": name})


def _slider_thumb(frame: Any) -> Any:
    label = frame.locator("label").get_by_text(SLIDER_LABEL, exact=True)
    label.wait_for(timeout=START_TIMEOUT_S * 1000)
    target = label.get_attribute("for")
    return frame.locator(f'[id="{target}"] [role="slider"]')


def _measure_mode(page: Any, url: str, mode: str, changes: int) -> ModeResult:
    _keep_moving(url)
    page.select_option("#scene-mode", mode)
    frame = page.frames[1]
    time.sleep(SETTLE_S)
    thumb = _slider_thumb(page.frame_locator("#scene"))
    frames_before, started = frame.evaluate("rcmScenePacing.frames"), time.monotonic()
    latencies, rates = [], []
    for index in range(changes):
        frame.evaluate("window.__rcmBenchKeys.length = 0")
        page.evaluate("window.__rcmBenchShown.length = 0")
        thumb.focus()
        thumb.press("ArrowRight" if index % 2 == 0 else "ArrowLeft")
        _wait(lambda: page.evaluate("window.__rcmBenchShown.length") > 0, 10.0,
              "the page to show the new beta")
        pressed = frame.evaluate("window.__rcmBenchKeys[0]")
        shown = page.evaluate("window.__rcmBenchShown[0]")
        latencies.append(shown - pressed)
        rates.append(page.evaluate("window.rcmConsole.latest.loop.rate_hz"))
        time.sleep(BETWEEN_S)
    frames = (frame.evaluate("rcmScenePacing.frames") - frames_before) / \
        (time.monotonic() - started)
    return ModeResult(mode, tuple(latencies), tuple(rates), frames)


def page_responsiveness(changes: int = 30, modes: tuple[str, ...] = SCENE_MODES,
                        progress: Callable[[str], None] = lambda text: None,
                        serve_args: tuple[str, ...] = ()) -> list[ModeResult]:
    """Each mode's `ModeResult`, from one console (`serve` with `serve_args`) and one
    Chromium tab."""
    problem = available()
    if problem is not None:
        raise RuntimeError(problem)
    with _served_console(serve_args) as url, playwright_sync.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            _slider_thumb(page.frame_locator("#scene"))
            _wait(lambda: page.evaluate("window.rcmConsole.messages") > 5, 20.0, "the stream")
            _wait(lambda: page.frames[1].evaluate("typeof rcmScenePacing") == "object",
                  20.0, "the scene's pacer")
            page.frames[1].evaluate(_KEY_TIMES)
            page.evaluate(_BETA_SHOWN)
            results = []
            for mode in modes:
                progress(f"page, 3D view {mode}")
                results.append(_measure_mode(page, url, mode, changes))
            return results
        finally:
            browser.close()
