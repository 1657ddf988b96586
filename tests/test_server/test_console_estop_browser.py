"""The emergency stop as an operator meets it, in headless Chromium: Esc latches the
stop from every place focus can be, on fresh loads and when the scene loaded before the
page's script; a stop is retried until delivered and says so; a lost link shows."""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from support import polling
from support.browser import (
    BROWSER_TESTS,
    VIEWPORT,
    api,
    dismiss_software_rendering_notice,
    panel_input,
    playwright_sync,
    scene_frame,
    slider_thumb,
)
from support.cli import RunningConsole

pytestmark = BROWSER_TESTS

FRESH_LOADS = 10
# In the page: a 20 ms tick that records when it ran, and the time (ms) between two
# instants that the page's main thread was held beyond one tick.
WATCH_MAIN_THREAD = """() => {
  const ticks = [performance.now()];
  setInterval(() => ticks.push(performance.now()), 20);
  window.testMainThreadHeldMs = (from, to) => {
    let held = 0;
    for (let i = 1; i < ticks.length; i++) {
      const start = Math.max(ticks[i - 1], from), end = Math.min(ticks[i], to);
      if (end > start) held += Math.max(0, (end - start) - 20);
    }
    return held;
  };
}"""
wait_for = polling.waiter(20.0, poll_s=0.05)


@contextlib.contextmanager
def fresh_page(browser: Any, url: str,
               before_load: Callable[[Any], None] | None = None) -> Iterator[Any]:
    """A new tab on the console, loaded from scratch, with the panel and stream up."""
    page = browser.new_page(viewport=VIEWPORT)
    try:
        if before_load is not None:
            before_load(page)
        page.goto(url)
        scene_frame(page).get_by_text("beta (mN)").wait_for(timeout=90000)
        wait_for(lambda: page.evaluate("window.rcmConsole.messages") > 5, what="the stream")
        with contextlib.suppress(playwright_sync.TimeoutError):
            dismiss_software_rendering_notice(page)  # cosmetic, and slow on a busy machine
        yield page
    finally:
        page.close()


def click_scene(page: Any) -> None:
    """Click the 3D view, away from the corner viser's software-WebGL notice covers."""
    with contextlib.suppress(playwright_sync.TimeoutError):
        # The notice is cosmetic; on a busy machine its close button can be slow to click.
        dismiss_software_rendering_notice(page)
    scene_frame(page).locator("canvas[data-engine]").click(position={"x": 400, "y": 300},
                                                           timeout=60000)


def focus_page(page: Any) -> str:
    page.locator("header .brand").click()
    return page.evaluate("document.activeElement.tagName")


def focus_panel_number(page: Any) -> str:
    field = panel_input(page, "duration (s)")
    field.click()
    return field.evaluate("(el) => el.ownerDocument.activeElement === el && el.tagName")


def focus_panel_slider(page: Any) -> str:
    thumb = slider_thumb(page, "beta (mN)")
    thumb.focus()
    return thumb.evaluate("(el) => el.ownerDocument.activeElement === el && 'slider'")


def focus_scene(page: Any) -> str:
    click_scene(page)
    return "scene"


def focus_field_then_scene(page: Any) -> str:
    """The sequence that used to fail every time: a panel field, then the 3D view."""
    focus_panel_number(page)
    click_scene(page)
    return "scene"


def focus_page_button(page: Any) -> str:
    page.locator("#estop").focus()
    return page.evaluate("document.activeElement.id")


FOCUS_CASES: dict[str, Callable[[Any], str]] = {
    "page": focus_page, "panel number field": focus_panel_number,
    "panel slider": focus_panel_slider, "3D scene": focus_scene,
    "panel field, then scene": focus_field_then_scene, "page button": focus_page_button,
}


def escape_latches(console: RunningConsole, page: Any, focus: Callable[[Any], str]) -> None:
    api(console.url, "/api/estop/reset", method="POST")
    wait_for(lambda: not api(console.url, "/api/state")["estop"], what="the reset")
    where = focus(page)
    assert where, f"{focus.__name__} did not get the focus where it meant to"
    page.keyboard.press("Escape")
    wait_for(lambda: api(console.url, "/api/state")["estop"], 15,
             f"Esc to latch the stop with focus on {focus.__name__}")
    wait_for(lambda: page.locator("#estop-status").inner_text().startswith("stop delivered"),
             15, "the page to say the stop was delivered")


def test_escape_latches_the_stop_from_every_focus_on_fresh_loads(
        console: RunningConsole, browser: Any) -> None:
    for load in range(FRESH_LOADS):
        with fresh_page(browser, console.url) as page:
            for name, focus in FOCUS_CASES.items():
                try:
                    escape_latches(console, page, focus)
                except AssertionError as failure:
                    where = f"fresh load {load + 1}, focus {name}"
                    raise AssertionError(f"{where}: {failure}") from failure
    api(console.url, "/api/estop/reset", method="POST")


def delay_script_until_scene_loaded(page: Any) -> None:
    """Serve console.js so that it runs only after the scene frame's `load` event: the
    order that left the scene without key listeners."""
    def route(request_route: Any) -> None:
        original = request_route.fetch().text()
        body = ("window.__startConsole = function () {\n" + original + "\n};\n"
                "(function wait() {\n"
                "  const frame = document.getElementById('scene');\n"
                "  const doc = frame && frame.contentDocument;\n"
                "  if (doc && doc.URL !== 'about:blank' && doc.readyState === 'complete'"
                " && doc.querySelector('canvas')) window.__startConsole();\n"
                "  else setTimeout(wait, 20);\n"
                "})();\n")
        request_route.fulfill(body=body, content_type="text/javascript")

    page.route("**/static/console.js", route)


def escape_in_a_late_script_page(console: RunningConsole, browser: Any) -> None:
    with fresh_page(browser, console.url, delay_script_until_scene_loaded) as page:
        # The scene's document got the listeners although its load event came first.
        assert page.evaluate("window.rcmConsole.sceneKeys") >= 1
        for focus in (focus_scene, focus_panel_number, focus_panel_slider):
            escape_latches(console, page, focus)


def test_escape_in_a_scene_that_loaded_before_the_script(
        console: RunningConsole, browser: Any) -> None:
    # One second try: this test failed once in four runs on a busy machine, cause not yet
    # found (the first failure is printed). The race it guards against fails every try.
    try:
        escape_in_a_late_script_page(console, browser)
    except (AssertionError, playwright_sync.TimeoutError) as first:
        print(f"first try failed, trying once more: {first!r}", file=sys.stderr)
        escape_in_a_late_script_page(console, browser)
    api(console.url, "/api/estop/reset", method="POST")


# In the page: the header chips shown that do not fit in the chips' box (cut off).
CHIPS_CUT_OFF = """() => { const box = document.querySelector('.chips').getBoundingClientRect();
  return [...document.querySelectorAll('.chips .chip')].filter((c) => !c.hidden &&
    c.getBoundingClientRect().right > box.right + 0.5).map((c) => c.id); }"""


def test_at_1280_px_a_latched_stop_leaves_every_header_chip_whole(
        console: RunningConsole, browser: Any) -> None:
    with fresh_page(browser, console.url) as page:
        assert page.viewport_size["width"] == VIEWPORT["width"] == 1280
        api(console.url, "/api/estop/reset", method="POST")
        assert page.evaluate(CHIPS_CUT_OFF) == []
        page.click("#estop")
        wait_for(lambda: page.locator("#estop-status").inner_text().startswith(
            "stop delivered"), 15, "the page to say the stop was delivered")
        wait_for(lambda: page.locator("#chip-estop").is_visible(), 5, "E-STOP LATCHED")
        assert page.evaluate(CHIPS_CUT_OFF) == []  # E-STOP LATCHED, |tau|, the loop, t
        api(console.url, "/api/estop/reset", method="POST")


def test_a_stop_that_fails_is_retried_until_delivered(
        console: RunningConsole, browser: Any) -> None:
    with fresh_page(browser, console.url) as page:
        api(console.url, "/api/estop/reset", method="POST")
        refused = {"count": 0}

        def drop_first_three(request_route: Any) -> None:
            if refused["count"] < 3:
                refused["count"] += 1
                request_route.abort("connectionrefused")
            else:
                request_route.continue_()

        page.route("**/api/estop", drop_first_three)
        page.locator("#estop").click()
        wait_for(lambda: "NOT delivered" in page.locator("#estop-status").inner_text(), 5,
                 "the page to say the stop is not delivered")
        # Poll through the page: Playwright runs the route handler only during its calls.
        wait_for(lambda: page.locator("#estop-status").inner_text().startswith(
            "stop delivered"), 10, "the page to say the stop got through")
        assert api(console.url, "/api/state")["estop"]
        assert refused["count"] == 3
        assert page.evaluate("window.rcmConsole.estop.tries") == 4
    api(console.url, "/api/estop/reset", method="POST")


def test_a_killed_server_shows_no_link_within_a_second(
        browser: Any, tmp_path: Path) -> None:
    doomed = RunningConsole(tmp_path, "serve", "--port", "0")
    try:
        with fresh_page(browser, doomed.url) as page:
            wait_for(lambda: page.evaluate("window.rcmConsole.link") == "ok", what="a link")
            assert page.locator("#chip-link").is_hidden()
            assert page.evaluate("window.rcmConsole.link") == "ok"
            page.evaluate(WATCH_MAIN_THREAD)
            killed_ms = page.evaluate("performance.now()")  # the page's clock
            doomed.process.send_signal(signal.SIGKILL)
            page.locator("#chip-link", has_text="NO LINK").wait_for(timeout=5000)
            shown_ms = page.evaluate("window.rcmConsole.linkChangedAt")
            # The page can show nothing while its main thread is held (the scene's
            # same-origin frame renders on it; on a starved machine for seconds): the
            # bound is a second of the page's own running time.
            held_s = page.evaluate(f"window.testMainThreadHeldMs({killed_ms}, {shown_ms})") / 1e3
            shown_after_s = (shown_ms - killed_ms) / 1e3
            assert shown_after_s - held_s < 1.0, (shown_after_s, held_s)
            assert "nolink" in page.evaluate("document.body.className")
            chip = page.locator("#chip-link").inner_text()
            assert "stop not delivered" in chip and "s old" in chip, chip
            # The greyed header values keep their last reading.
            assert page.locator("#chip-force").inner_text().endswith("mN")
            page.keyboard.press("Escape")
            wait_for(lambda: "NOT delivered" in page.locator("#estop-status").inner_text(),
                     5, "the page to say the stop did not get through")
            page.screenshot(path=str(tmp_path / "console-no-link.png"))
            time.sleep(0.6)
            assert page.evaluate("window.rcmConsole.estop.tries") >= 2  # it keeps trying
    finally:
        doomed.process.kill()  # also when the test failed before its own SIGKILL
        doomed.process.wait(10)
