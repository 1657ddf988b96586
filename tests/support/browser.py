"""Headless Chromium on the console: the browser, its page, viser's panel frame."""

from __future__ import annotations

import contextlib
import json
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import playwright.sync_api as playwright_sync
import pytest

from server.benchmarks.page import CHROMIUM, CHROMIUM_ARGS, VIEWPORT
from server.web.confirm_click import confirm_label
from server.web.guard import CHANGE_HEADERS
from support import polling

# A browser test module's `pytestmark`: marked `browser`, skipped without Debian's
# chromium (tests/run.sh installs it).
BROWSER_TESTS = [pytest.mark.browser,
                 pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                    reason="Debian's chromium is not installed (tests/run.sh)")]


def api(url: str, path: str, body: dict[str, Any] | None = None,
        method: str | None = None) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        url + path.lstrip("/"), data=data, method=method or ("POST" if data else "GET"),
        headers={"Content-Type": "application/json", **CHANGE_HEADERS})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(request, timeout=10) as response:
        return json.load(response)


wait_for = polling.waiter(20.0, poll_s=0.1)


@contextlib.contextmanager
def console_page(url: str, panel_ready: Callable[[Any], Any]) -> Iterator[Any]:
    """A headless Chromium page on the console at `url`, once viser counts it as a
    client, the locator `panel_ready(scene_frame(page))` shows and the stream flows;
    viser's software-WebGL notice closed."""
    with playwright_sync.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            with console_page_in(browser, url, panel_ready) as page:
                yield page
        finally:
            browser.close()


@contextlib.contextmanager
def console_page_in(browser: Any, url: str, panel_ready: Callable[[Any], Any]
                    ) -> Iterator[Any]:
    """`console_page` in a browser already launched (a module's `browser` fixture)."""
    page = browser.new_page(viewport=VIEWPORT)
    try:
        page.goto(url)
        # The panel only takes a client's input after its first camera message,
        # which is also when the server counts it as connected.
        wait_for(lambda: api(url, "/api/health")["viser_clients"] >= 1, 60,
                 "the viser client to connect")
        panel_ready(scene_frame(page)).wait_for(timeout=90000)
        wait_for(lambda: page.evaluate("window.rcmConsole.messages") > 5, 20,
                 "the stream")
        dismiss_software_rendering_notice(page)
        yield page
    finally:
        page.close()


def dismiss_software_rendering_notice(page: Any) -> None:
    """viser warns about software WebGL (the CI browser has no GPU); close the note."""
    notice = scene_frame(page).locator(".mantine-Notification-root",
                                       has_text="Software WebGL")
    if notice.count():
        notice.locator("button").first.click()


def scene_frame(page: Any) -> Any:
    return page.frame_locator("#scene")


def panel_input(page: Any, label: str) -> Any:
    """The panel's input labelled `label` (viser points the label at it)."""
    frame = scene_frame(page)
    target = frame.locator("label").get_by_text(label, exact=True).get_attribute("for")
    return frame.locator(f'[id="{target}"]')


def panel_text_input(page: Any, label: str) -> Any:
    """The panel text input labelled `label`: the input in the label's row (viser's
    label points at an id the input does not carry)."""
    label_element = scene_frame(page).locator("label").get_by_text(label, exact=True)
    return label_element.locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input")


def slider_thumb(page: Any, label: str) -> Any:
    """The thumb of the panel slider labelled `label` (viser labels the slider's root)."""
    frame = scene_frame(page)
    target = frame.locator("label").get_by_text(label, exact=True).get_attribute("for")
    return frame.locator(f'[id="{target}"] [role="slider"]')


def click_confirmed(page: Any, name: str) -> None:
    """Click the panel button `name` that asks for a second click (its label then says
    so in this browser: server.web.confirm_click `ConfirmClick`), and confirm."""
    frame = scene_frame(page)
    frame.get_by_role("button", name=name, exact=True).click()
    frame.get_by_role("button", name=confirm_label(name), exact=True).click()
