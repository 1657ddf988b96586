"""web_assets/scene_pacing.js in Chromium (software WebGL, as a machine without a GPU):
the 3D view's modes live, light and off, picked in the page's header, kept per browser,
and a scene that keeps drawing on every fresh load."""

from __future__ import annotations

import time
from typing import Any

from support.browser import BROWSER_TESTS, api, console_page, scene_frame, wait_for
from support.cli import RunningConsole

from server.web.scene_demand import LIGHT_POSE_RATE_HZ, OFF_POSE_RATE_HZ

pytestmark = BROWSER_TESTS

FRESH_LOADS = 5


def panel_ready(panel: Any) -> Any:
    return panel.get_by_text("beta (mN)")


def frames_in(page: Any, seconds: float) -> int:
    """The scene's drawing frames over `seconds`."""
    frame = page.frames[1]
    before = frame.evaluate("rcmScenePacing.frames")
    time.sleep(seconds)
    return frame.evaluate("rcmScenePacing.frames") - before


def panel_time(page: Any) -> str:
    """The panel status's twin time line (it updates at 10 Hz)."""
    return scene_frame(page).get_by_text("loop 100 Hz", exact=False).first.text_content()


def test_software_webgl_starts_light_and_each_mode_paces_the_scene(
        console: RunningConsole) -> None:
    api(console.url, "/api/master/preset", {"name": "sweep"})  # the scene keeps changing
    with console_page(console.url, panel_ready) as page:
        frame = page.frames[1]
        assert frame.evaluate("rcmScenePacing.software")  # the CI browser has no GPU
        assert page.eval_on_selector("#scene-mode", "e => e.value") == "light"
        assert 1 <= frames_in(page, 4.0) <= 4 * 2 + 2  # LIGHT_FPS = 2

        page.select_option("#scene-mode", "live")
        assert frame.evaluate("rcmScenePacing.mode") == "live"
        assert frames_in(page, 4.0) > 4 * 2 + 2

        page.select_option("#scene-mode", "off")
        time.sleep(0.5)
        before = panel_time(page)
        assert frames_in(page, 3.0) == 0
        assert panel_time(page) != before  # the panel still applies viser's messages
        assert page.frames[1].evaluate(
            "document.documentElement.classList.contains('rcm-scene-off')")

        page.select_option("#scene-mode", "live")
        assert frames_in(page, 3.0) > 0


def test_the_choice_is_kept_for_the_browser_across_a_reload(
        console: RunningConsole) -> None:
    with console_page(console.url, panel_ready) as page:
        page.select_option("#scene-mode", "off")
        page.reload()
        panel_ready(scene_frame(page)).wait_for(timeout=90000)
        wait_for(lambda: page.frames[1].evaluate("typeof rcmScenePacing") == "object", 20,
                 "the pacer")
        assert page.frames[1].evaluate("rcmScenePacing.mode") == "off"
        wait_for(lambda: page.eval_on_selector("#scene-mode", "e => e.value") == "off", 5,
                 "the header to show the mode")
        page.select_option("#scene-mode", "light")


def test_the_scene_keeps_drawing_on_every_fresh_load(console: RunningConsole) -> None:
    # A pacer that held the render loop by its callback stalled it on 1 load in 4.
    api(console.url, "/api/master/preset", {"name": "sweep"})
    for load in range(FRESH_LOADS):
        with console_page(console.url, panel_ready) as page:
            page.select_option("#scene-mode", "live")
            assert frames_in(page, 3.0) > 0, f"load {load}: the 3D view stopped drawing"


def test_the_server_poses_the_scene_as_often_as_the_page_draws_it(
        console: RunningConsole) -> None:
    def pose_rate_hz() -> float:
        return api(console.url, "/api/stats")["scene_pose_rate_hz"]

    full_hz = pose_rate_hz()
    with console_page(console.url, panel_ready) as page:
        page.select_option("#scene-mode", "light")
        wait_for(lambda: pose_rate_hz() == LIGHT_POSE_RATE_HZ, 5, "the light pose rate")
        page.select_option("#scene-mode", "off")
        wait_for(lambda: pose_rate_hz() == OFF_POSE_RATE_HZ, 5, "the off pose rate")
        before = panel_time(page)
        time.sleep(0.5)
        assert panel_time(page) != before  # the panel keeps its own rate
        page.select_option("#scene-mode", "live")
        wait_for(lambda: pose_rate_hz() == full_hz, 5, "the full pose rate")
        assert frames_in(page, 3.0) > 0
        page.select_option("#scene-mode", "off")
        wait_for(lambda: pose_rate_hz() == OFF_POSE_RATE_HZ, 5, "the off pose rate")
    wait_for(lambda: pose_rate_hz() == full_hz, 10, "the full rate once the page left")
