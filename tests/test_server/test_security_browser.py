"""The console with an operator token, in headless Chromium (Debian's, via Playwright), as
an operator and a viewer use it: the page's token field and the panel's unlock, each
in its own place; the emergency stop works for everyone."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.browser import (
    BROWSER_TESTS,
    VIEWPORT,
    click_confirmed,
    dismiss_software_rendering_notice,
    panel_text_input,
    scene_frame,
    slider_thumb,
    wait_for,
)
from support.cli import RunningConsole
from support.console import TOKEN

from server.web.guard import CHANGE_HEADERS
from server.web.panel_access import OPERATOR_TEXT

pytestmark = BROWSER_TESTS


def get_json(url: str, path: str) -> dict[str, Any]:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(url + path.lstrip("/"), timeout=10) as response:
        return json.load(response)


def post_status(url: str, path: str, token: str | None = None) -> int:
    headers = dict(CHANGE_HEADERS) if token is None else {
        **CHANGE_HEADERS, "Authorization": f"Bearer {token}"}
    request = urllib.request.Request(url + path.lstrip("/"), data=b"", method="POST",
                                     headers=headers)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningConsole]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RCM_CONSOLE_TOKEN", TOKEN)
        tmp = tmp_path_factory.mktemp("console")
        running = RunningConsole(tmp, "serve", "--port", "0", "--sessions-dir",
                                 str(tmp / "sessions"))
    try:
        yield running
    finally:
        running.stop()


def open_console(browser: Any, console: RunningConsole) -> Any:
    """A new browser context (its own sessionStorage) showing the console."""
    page = browser.new_context(viewport=VIEWPORT).new_page()
    clients = get_json(console.url, "/api/health")["viser_clients"]
    page.goto(console.url)
    wait_for(lambda: get_json(console.url, "/api/health")["viser_clients"] > clients, 60,
             "the viser client to connect")
    scene_frame(page).get_by_text("beta (mN)").wait_for(timeout=90000)
    wait_for(lambda: page.evaluate("window.rcmConsole.messages") > 3, 20, "the stream")
    dismiss_software_rendering_notice(page)
    return page


def test_page_token_field_lets_the_operator_act(console: RunningConsole, browser: Any,
                                                tmp_path: Path) -> None:
    page = open_console(browser, console)
    try:
        assert page.locator("#operator").is_visible()
        # The footer, token field included, stays one line at 1280 px.
        heights = page.evaluate("Array.from(document.querySelectorAll('footer > *'))"
                                ".map((e) => e.getBoundingClientRect().height)")
        assert max(heights) <= 20, heights
        wait_for(lambda: page.locator("#operator-state").inner_text() == "viewer", 10,
                 "the viewer state")
        # The e-stop is open to viewers; releasing it is not.
        page.locator("#estop").click()
        wait_for(lambda: get_json(console.url, "/api/state")["estop"], 10, "the e-stop")
        page.locator("#estop-reset").click()
        wait_for(lambda: page.locator("#operator-state").inner_text() == "token needed", 10,
                 "the page to ask for the token")
        assert get_json(console.url, "/api/state")["estop"]

        page.locator("#operator-token").fill("not-the-token")
        page.locator("#operator-token").press("Enter")
        wait_for(lambda: page.locator("#operator-state").inner_text() == "wrong token", 10,
                 "the wrong-token state")
        page.locator("#operator-token").fill(TOKEN)
        page.locator("#operator-token").press("Enter")
        wait_for(lambda: page.locator("#operator-state").inner_text() == "operator", 10,
                 "the operator state")
        page.locator("#estop-reset").click()
        wait_for(lambda: not get_json(console.url, "/api/state")["estop"], 10, "the release")
        # Kept for this tab: a reload still operates.
        page.reload()
        wait_for(lambda: page.locator("#operator-state").inner_text() == "operator", 20,
                 "the operator state after a reload")
        page.screenshot(path=str(tmp_path / "page-operator.png"))
    finally:
        page.context.close()


def test_panel_is_locked_until_the_token_is_entered(console: RunningConsole, browser: Any,
                                                    tmp_path: Path) -> None:
    viewer = open_console(browser, console)
    operator = open_console(browser, console)
    try:
        for page in (viewer, operator):
            frame = scene_frame(page)
            wait_for(lambda f=frame: f.get_by_text("Viewing.").count() > 0, 20,
                     "the viewer note")
            assert frame.get_by_role("button", name="Reset twin").is_disabled()
            assert slider_thumb(page, "beta (mN)").get_attribute("aria-disabled") == "true"
            assert frame.get_by_role("button", name="EMERGENCY STOP").is_enabled()
        viewer.screenshot(path=str(tmp_path / "panel-locked.png"))

        frame = scene_frame(operator)
        field = panel_text_input(operator, "operator token")
        field.fill(TOKEN)
        field.press("Tab")  # commit the field's value
        frame.get_by_role("button", name="Unlock controls").click()
        wait_for(lambda: frame.get_by_text(OPERATOR_TEXT.split("**")[1]).count() > 0, 15,
                 "the operator note")
        wait_for(lambda: frame.get_by_role("button", name="Reset twin").is_enabled(), 10,
                 "the operator's controls")
        assert slider_thumb(operator, "beta (mN)").get_attribute("aria-disabled") != "true"
        assert scene_frame(viewer).get_by_role("button", name="Reset twin").is_disabled()
        assert slider_thumb(viewer, "beta (mN)").get_attribute("aria-disabled") == "true"
        assert panel_text_input(operator, "operator token").count() == 0 or \
            not panel_text_input(operator, "operator token").is_visible()
        operator.screenshot(path=str(tmp_path / "panel-unlocked.png"))

        before = get_json(console.url, "/api/state")["step"]
        click_confirmed(operator, "Reset twin")
        wait_for(lambda: get_json(console.url, "/api/state")["step"] < before, 10,
                 "the operator's reset")
        # The viewer's e-stop still works, and the operator releases it from the panel.
        scene_frame(viewer).get_by_role("button", name="EMERGENCY STOP").click()
        wait_for(lambda: get_json(console.url, "/api/state")["estop"], 10, "the e-stop")
        assert scene_frame(viewer).get_by_role("button", name="Reset E-stop").is_disabled()
        reset = frame.get_by_role("button", name="Reset E-stop")
        wait_for(reset.is_enabled, 10, "Reset E-stop for the operator")
        click_confirmed(operator, "Reset E-stop")
        wait_for(lambda: not get_json(console.url, "/api/state")["estop"], 10, "the release")
        assert post_status(console.url, "/api/reset") == 401
        print(f"\nscreenshots: {tmp_path}")
    finally:
        viewer.context.close()
        operator.context.close()
    errors = console.stderr_path.read_text()
    assert "Traceback" not in errors and "ERROR" not in errors, errors[-2000:]
