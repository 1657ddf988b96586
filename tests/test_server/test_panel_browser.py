"""The control panel as an operator meets it, in headless Chromium at 1280x800: where
to start is in view without scrolling; the resets ask for a second click (in the
browser that clicked only), the emergency stop never does; "Start recording" is not
the e-stop's red; the sliders' thumbs carry their labels' names; the eye angle starts
at the paper's 10 deg."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from support.browser import (
    BROWSER_TESTS,
    VIEWPORT,
    api,
    click_confirmed,
    panel_text_input,
    scene_frame,
    slider_thumb,
    wait_for,
)
from support.cli import RunningConsole

from controller.requests import RotateEye, request_bounds
from server.web.confirm_click import CONFIRM_WINDOW_S, confirm_label
from server.web.panel import START_HERE

pytestmark = BROWSER_TESTS


def in_view(page: Any, locator: Any) -> bool:
    """Whether `locator` (in the scene's frame) is inside the browser window, unscrolled."""
    frame_box = page.locator("#scene").bounding_box()
    box = locator.bounding_box()
    return box is not None and frame_box["y"] + box["y"] + box["height"] <= min(
        VIEWPORT["height"], frame_box["y"] + frame_box["height"])


def test_where_to_start_is_in_view_at_1280x800(page: Any, tmp_path: Path) -> None:
    frame = scene_frame(page)
    hint = frame.get_by_text(START_HERE.split("**")[1])
    for locator in (hint, frame.get_by_role("button", name="Paper signal set"),
                    frame.get_by_role("button", name="Sweep"),
                    frame.get_by_role("button", name="Trocar close-up"),
                    frame.get_by_role("button", name="EMERGENCY STOP")):
        assert in_view(page, locator), locator
    page.screenshot(path=str(tmp_path / "panel-1280x800.png"))


def test_reset_twin_acts_on_the_second_click_only(console: RunningConsole,
                                                  page: Any) -> None:
    frame = scene_frame(page)
    wait_for(lambda: api(console.url, "/api/state")["t_s"] > 2.0, 20, "the twin to run")
    frame.get_by_role("button", name="Reset twin", exact=True).click()
    confirm = frame.get_by_role("button", name=confirm_label("Reset twin"), exact=True)
    confirm.wait_for(timeout=5000)
    time.sleep(1.0)
    assert api(console.url, "/api/state")["t_s"] > 2.0  # not reset by one click
    # Unconfirmed, the button comes back as it was.
    frame.get_by_role("button", name="Reset twin", exact=True).wait_for(
        timeout=(CONFIRM_WINDOW_S + 5) * 1000)
    assert api(console.url, "/api/state")["t_s"] > 2.0
    click_confirmed(page, "Reset twin")
    wait_for(lambda: api(console.url, "/api/state")["t_s"] < 2.0, 10, "the reset")


def test_reset_estop_asks_for_a_second_click_the_stop_never(
        console: RunningConsole, page: Any) -> None:
    frame = scene_frame(page)
    frame.get_by_role("button", name="EMERGENCY STOP").click()  # one click: stopped
    wait_for(lambda: api(console.url, "/api/state")["estop"], 10, "the stop")
    reset = frame.get_by_role("button", name="Reset E-stop", exact=True)
    wait_for(reset.is_enabled, 10, "Reset E-stop enabled")
    reset.click()
    frame.get_by_role("button", name=confirm_label("Reset E-stop"), exact=True).wait_for(
        timeout=5000)
    time.sleep(1.0)
    assert api(console.url, "/api/state")["estop"]
    frame.get_by_role("button", name=confirm_label("Reset E-stop"), exact=True).click()
    wait_for(lambda: not api(console.url, "/api/state")["estop"], 10, "the release")


def test_reset_learning_asks_for_a_second_click(page: Any) -> None:
    frame = scene_frame(page)
    frame.get_by_role("button", name="Reset learning", exact=True).click()
    frame.get_by_role("button", name=confirm_label("Reset learning"), exact=True).wait_for(
        timeout=5000)
    frame.get_by_role("button", name=confirm_label("Reset learning"), exact=True).click()
    frame.get_by_role("button", name="Reset learning", exact=True).wait_for(timeout=5000)


def test_one_click_in_one_browser_does_not_arm_another(console: RunningConsole,
                                                       page: Any) -> None:
    other = page.context.browser.new_page(viewport=VIEWPORT)
    try:
        other.goto(console.url)
        theirs = scene_frame(other).get_by_role("button", name="Reset twin", exact=True)
        theirs.wait_for(timeout=60000)
        wait_for(lambda: api(console.url, "/api/state")["t_s"] > 2.0, 20, "the twin to run")
        scene_frame(page).get_by_role("button", name="Reset twin", exact=True).click()
        scene_frame(page).get_by_role("button", name=confirm_label("Reset twin"),
                                      exact=True).wait_for(timeout=5000)
        assert theirs.is_visible()  # the other browser's button still says "Reset twin"
        theirs.click()  # its first click, not a confirmation
        time.sleep(1.0)
        assert api(console.url, "/api/state")["t_s"] > 2.0
    finally:
        other.close()


def test_start_recording_is_not_the_emergency_stops_red(page: Any) -> None:
    frame = scene_frame(page)
    colour = frame.get_by_role("button", name="Start recording").evaluate(
        "(el) => getComputedStyle(el).backgroundColor")
    estop = frame.get_by_role("button", name="EMERGENCY STOP").evaluate(
        "(el) => getComputedStyle(el).backgroundColor")
    assert colour != estop, (colour, estop)


def test_slider_thumbs_are_named_after_their_labels(page: Any) -> None:
    for label in ("beta (mN)", "c (mN)", "theta1 rate (rad/s)", "angle (rad)"):
        thumb = slider_thumb(page, label)
        wait_for(lambda t=thumb, name=label: t.get_attribute("aria-label") == name, 10,
                 f"the {label} thumb's name")
    frame = scene_frame(page)
    assert frame.get_by_role("slider", name="beta (mN)", exact=True).count() == 1


def test_the_eye_angle_starts_at_the_papers_10_degrees(console: RunningConsole,
                                                      page: Any) -> None:
    thumb = slider_thumb(page, request_bounds(RotateEye, "angle_rad").label)
    assert abs(float(thumb.get_attribute("aria-valuenow")) - math.pi / 18) < 1e-6
    before = api(console.url, "/api/events")["seq"]
    scene_frame(page).get_by_role("button", name="Rotate eye", exact=True).click()
    rotation = wait_for(lambda: next((e for e in api(console.url, f"/api/events?since={before}")
                                      ["events"] if e["kind"] == "eye-rotation"), None),
                        20, "the panel's eye rotation in the log")
    assert rotation["source"] == "panel"
    assert abs(rotation["data"]["angle_rad"] - math.pi / 18) < 1e-9


def test_a_recording_label_typed_in_one_browser_stays_in_it(console: RunningConsole,
                                                           page: Any) -> None:
    other = page.context.browser.new_page(viewport=VIEWPORT)
    try:
        other.goto(console.url)
        theirs = panel_text_input(other, "recording label")
        theirs.wait_for(timeout=60000)
        mine = panel_text_input(page, "recording label")
        mine.fill("mine")
        mine.press("Tab")  # commit the field's value
        time.sleep(1.0)
        assert theirs.input_value(timeout=60000) == ""
        scene_frame(page).get_by_role("button", name="Start recording").click()
        wait_for(lambda: api(console.url, "/api/recording")["recording"], 10, "recording")
        assert "mine" in api(console.url, "/api/recording")["file"]
    finally:
        other.close()
        if api(console.url, "/api/recording")["recording"]:
            api(console.url, "/api/recording/stop", method="POST")
