"""End to end in headless Chromium (Debian's package, driven by Playwright): open the
console as a user would, drive it from the panel, the keyboard and the API, watch the
twin, the traces and the force, and save a screenshot."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from support.browser import (
    BROWSER_TESTS,
    VIEWPORT,
    api,
    click_confirmed,
    dismiss_software_rendering_notice,
    scene_frame,
    slider_thumb,
    wait_for,
)
from support.cli import RunningConsole

pytestmark = BROWSER_TESTS


def test_panel_and_api_change_one_state(console: RunningConsole, page: Any) -> None:
    before = api(console.url, "/api/params")["beta_mN"]
    thumb = slider_thumb(page, "beta (mN)")
    thumb.focus()
    for _ in range(3):
        thumb.press("ArrowRight")
    moved = wait_for(lambda: (b := api(console.url, "/api/params")["beta_mN"]) != before
                     and b, what="/api/params to follow the beta slider")
    assert moved > before
    api(console.url, "/api/params", {"c_mN": 150.0}, method="PUT")
    c_thumb = slider_thumb(page, "c (mN)")
    wait_for(lambda: c_thumb.get_attribute("aria-valuenow") == "150",
             what="the c slider to follow /api/params")
    api(console.url, "/api/params", {"beta_mN": before, "c_mN": 100.0}, method="PUT")
    wait_for(lambda: slider_thumb(page, "beta (mN)").get_attribute("aria-valuenow")
             == f"{before:g}", what="the beta slider to follow /api/params")


def test_keyboard_master_moves_the_twin(console: RunningConsole, page: Any) -> None:
    api(console.url, "/api/reset", method="POST")
    start = api(console.url, "/api/state")
    page.locator("header .brand").click()  # focus the console page, not the scene
    page.keyboard.down("ArrowRight")
    moving = wait_for(lambda: (s := api(console.url, "/api/state"))["theta_rad"][0]
                      > start["theta_rad"][0] + 0.01 and s, what="theta1 to grow")
    assert moving["master"]["theta1_rad_s"] > 0
    page.keyboard.up("ArrowRight")
    wait_for(lambda: api(console.url, "/api/master")["theta1_rad_s"] == 0.0,
             what="the master to stop on key release")
    # Keys pressed while the 3D scene has focus drive the master as well. The click
    # must reach the canvas: viser's software-WebGL notice can appear after the page
    # fixture closed it, over the scene's top left corner.
    dismiss_software_rendering_notice(page)
    scene_frame(page).locator("canvas[data-engine]").click(position={"x": 400, "y": 300})
    page.keyboard.down("KeyW")
    wait_for(lambda: api(console.url, "/api/master")["insertion_mm_s"] > 0,
             what="W to insert")
    page.keyboard.up("KeyW")
    wait_for(lambda: api(console.url, "/api/master")["insertion_mm_s"] == 0.0,
             what="the insertion to stop")


def test_rotate_eye_force_rises_then_falls_under_adaptive(
        console: RunningConsole, page: Any, tmp_path: Path) -> None:
    api(console.url, "/api/params", {"strategy": "adaptive"}, method="PUT")
    api(console.url, "/api/reset", method="POST")
    params = api(console.url, "/api/params")
    threshold = params["beta_mN"] + params["c_mN"]
    wait_for(lambda: page.evaluate("window.rcmConsole.latest.t_s") < 2.0, 10,
             what="the page to show the reset twin")
    t_before = page.evaluate("window.rcmConsole.latest.t_s")
    page.evaluate("window.rcmConsole.moduleCounts = {}")
    scene_frame(page).get_by_role("button", name="Rotate eye").click()

    def force_trace() -> tuple[list[float], list[float]]:
        """The page's own |tau| trace since the rotation: (t in s, |tau| in mN)."""
        columns = page.evaluate("({t: window.rcmConsole.columns.t,"
                                " f: window.rcmConsole.columns.norm})")
        pairs = [(t, f) for t, f in zip(columns["t"], columns["f"], strict=True)
                 if t > t_before]
        return [t for t, _ in pairs], [f for _, f in pairs]

    wait_for(lambda: max(force_trace()[1], default=0.0) > threshold, 15,
             what="|tau| to rise above beta + c")
    page.screenshot(path=str(tmp_path / "console-force-high.png"))  # the red arrow

    def fell_back() -> bool:
        """A second after the peak, the median |tau| of the last second is <= beta + c."""
        times, forces = force_trace()
        peak_t = times[forces.index(max(forces))]
        recent = sorted(f for t, f in zip(times, forces, strict=True) if t > times[-1] - 1.0)
        return times[-1] - peak_t > 1.0 and recent[len(recent) // 2] <= threshold

    wait_for(fell_back, 20, what="|tau| to fall back to beta + c")
    forces = force_trace()[1]
    assert forces[-1] < max(forces)
    modules = page.evaluate("window.rcmConsole.moduleCounts")
    assert modules.get("human-caused", 0) > 0, modules  # the adaptive strategy acted
    header = page.locator("#chip-force").inner_text()
    assert header.startswith("|τ|") and header.endswith("mN")
    assert page.locator("#chip-strategy").inner_text() == "adaptive"

    # The traces are live: they keep growing with the twin's time.
    length = page.evaluate("window.rcmConsole.columns.t.length")
    wait_for(lambda: page.evaluate("window.rcmConsole.columns.t.length") != length, 5,
             what="the traces to move")

    # Show the panel from its top (e-stop and status) in the screenshot.
    scene_frame(page).get_by_role("button", name="EMERGENCY STOP").scroll_into_view_if_needed()
    shot = tmp_path / "console.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    print(f"\nscreenshot: {shot}")


def test_trace_scales_fit_their_units(console: RunningConsole, page: Any) -> None:
    """Regression: flat traces (the twin at rest) were drawn on uPlot's default 0..100,
    which read as 100 mm of joint travel or 100 rad."""
    wait_for(lambda: page.evaluate("window.rcmConsole.messages") > 20, 20, "the stream")
    ranges = {r["unit"]: r for r in page.evaluate("window.rcmConsole.traceRanges()")}
    assert ranges["rad"]["max"] - ranges["rad"]["min"] < 2.0, ranges["rad"]
    assert ranges["mm"]["max"] - ranges["mm"]["min"] < 30.0, ranges["mm"]


def test_emergency_stop_from_the_page(console: RunningConsole, page: Any) -> None:
    page.locator("#estop").click()
    wait_for(lambda: api(console.url, "/api/state")["estop"], what="the e-stop to latch")
    wait_for(lambda: page.locator("#chip-estop").is_visible(), what="the banner")
    assert page.locator("#estop-reset").is_enabled()
    page.keyboard.down("ArrowLeft")
    time.sleep(0.3)
    page.keyboard.up("ArrowLeft")
    assert api(console.url, "/api/master")["theta1_rad_s"] == 0.0  # refused while latched
    # ... and the page says so, not only the browser's console.
    page.locator("#refusal", has_text="409").wait_for(timeout=5000)
    click_confirmed(page, "Reset E-stop")
    wait_for(lambda: not api(console.url, "/api/state")["estop"], what="the panel's reset")
    wait_for(lambda: not page.locator("#chip-estop").is_visible(), what="banner to go")


def test_the_scene_opens_directly_on_its_own_too(console: RunningConsole, page: Any) -> None:
    """/viser/ outside the console page: viser's client finds its socket at /viser."""
    direct = page.context.browser.new_page(viewport=VIEWPORT)
    try:
        before = api(console.url, "/api/health")["viser_clients"]
        direct.goto(console.url + "viser/")
        direct.get_by_role("button", name="Rotate eye").wait_for(timeout=30000)
        wait_for(lambda: api(console.url, "/api/health")["viser_clients"] > before, 30,
                 "the direct client to connect")
    finally:
        direct.close()


def test_the_api_documentation_renders_offline(console: RunningConsole, page: Any) -> None:
    docs = page.context.browser.new_page(viewport=VIEWPORT)
    try:
        docs.goto(console.url + "docs")
        docs.get_by_text("/api/eye-rotation").first.wait_for(timeout=30000)
        assert docs.get_by_text("/api/params").count() >= 2  # GET and PUT
    finally:
        docs.close()


def test_try_it_out_in_the_api_documentation_can_change_the_console(
        console: RunningConsole, page: Any) -> None:
    """Regression: /docs' "Try it out" sent no X-RCM-Request, so every change it tried
    got 403; the schema now declares the header, prefilled."""
    api(console.url, "/api/estop/reset", method="POST")
    docs = page.context.browser.new_page(viewport=VIEWPORT)
    try:
        docs.goto(console.url + "docs")
        operation = docs.locator("#operations-console-post_estop_api_estop_post")
        operation.locator(".opblock-summary").click()
        operation.get_by_role("button", name="Try it out").click()
        operation.get_by_role("button", name="Execute").click()
        operation.locator(".live-responses-table tbody .response-col_status").first.wait_for(
            timeout=10000)
        assert operation.locator(".live-responses-table tbody .response-col_status").first \
            .inner_text().strip() == "200"
        wait_for(lambda: api(console.url, "/api/state")["estop"], 5, "the e-stop")
    finally:
        docs.close()
        api(console.url, "/api/estop/reset", method="POST")


def test_the_server_logged_no_errors(console: RunningConsole, page: Any) -> None:
    """Everything above ran without an exception in the server (loop, scene, proxy)."""
    log = console.stderr_path.read_text()
    assert "Traceback" not in log and "ERROR" not in log, log
