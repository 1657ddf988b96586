"""The comparison page (web_assets/compare.html) in headless Chromium: two recorded
sessions, then a session and its re-run, chosen by URL and by the dropdowns; both runs'
metrics shown side by side and every trace overlaid. The screenshots go to the test's
folder, the README's (console_compare.png) also to $RCM_SCREENSHOTS_DIR (docs/figures)
when it is set."""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.browser import BROWSER_TESTS, VIEWPORT, console_page_in, scene_frame, wait_for
from support.console import Served, served_console
from support.sessions import scripted_session

pytestmark = BROWSER_TESTS

FIXED = "20250101-100000-fixed"
ADAPTIVE = "20250101-100500-adaptive"
SCREENSHOTS_ENV = "RCM_SCREENSHOTS_DIR"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    directory = tmp_path_factory.mktemp("sessions")
    scripted_session(directory / f"{FIXED}.mcap", "fixed")
    scripted_session(directory / f"{ADAPTIVE}.mcap", "adaptive")
    with served_console(directory, token=None) as served:
        yield served


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    page = browser.new_page(viewport=VIEWPORT)
    try:
        yield page
    finally:
        page.close()


def shown(page: Any) -> dict[str, Any]:
    """Wait for the page to show a comparison; the API's answer it shows."""
    wait_for(lambda: page.evaluate("window.rcmCompare && window.rcmCompare.status")
             in ("shown", "error"), 30, what="the comparison")
    assert page.evaluate("window.rcmCompare.status") == "shown", \
        page.locator("#status").inner_text()
    return page.evaluate("window.rcmCompare.data")


def metric_cells(page: Any, label: str) -> list[str]:
    """The A and B cells of the metrics table's row `label`."""
    return page.locator(f'#metrics tr[data-metric="{label}"] td').all_inner_texts()[1:]


def panel_input(page: Any, label: str) -> Any:
    """The input of the panel control labelled `label` (viser labels the input)."""
    frame = scene_frame(page)
    target = frame.locator("label").get_by_text(label, exact=True).get_attribute("for")
    return frame.locator(f'[id="{target}"]')


def legend(page: Any) -> list[str]:
    return [text.strip() for text in page.locator(".u-legend .u-label").all_inner_texts()]


def save_screenshot(page: Any, folder: Path, name: str, readme: bool = False) -> Path:
    """The page's screenshot in `folder`; the README's also in $RCM_SCREENSHOTS_DIR."""
    shot = folder / name
    page.screenshot(path=str(shot), full_page=True)
    if readme and os.environ.get(SCREENSHOTS_ENV):
        target = Path(os.environ[SCREENSHOTS_ENV])
        target.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, target / name)
    print(f"\nscreenshot: {shot}")
    return shot


def test_two_sessions_side_by_side(served: Served, page: Any, tmp_path: Path) -> None:
    page.goto(f"{served.url}/compare?a={ADAPTIVE}&b={FIXED}")
    data = shown(page)
    adaptive, fixed = data["runs"]
    assert (adaptive["id"], fixed["id"], data["reference"]) == (ADAPTIVE, FIXED, 1)

    # Both runs' metrics, as the API gives them, side by side.
    assert metric_cells(page, "strategy") == ["adaptive", "fixed"]
    assert metric_cells(page, "mean |τ| (mN)") == [
        f"{adaptive['metrics']['mean_force_mN']:.1f}", f"{fixed['metrics']['mean_force_mN']:.1f}"]
    assert metric_cells(page, "peak |τ| (mN)") == [
        f"{adaptive['metrics']['peak_force_mN']:.1f}", f"{fixed['metrics']['peak_force_mN']:.1f}"]
    assert metric_cells(page, "force reduction (%)") == [
        f"{adaptive['relative']['force_reduction_pct']:.1f}", "ref."]
    assert metric_cells(page, "θ1 range (rad)") == [
        f"{adaptive['metrics']['theta1_range_rad']:.4f}",
        f"{fixed['metrics']['theta1_range_rad']:.4f}"]
    assert metric_cells(page, "angle range (% of ref.)")[1] == "ref."
    assert len(metric_cells(page, "recovery to β + c (s)")) == 2

    # Every trace of both runs, each run with its own beta lines.
    assert page.locator(".uplot").count() == 4
    labels = legend(page)
    for channel in ("|τ|", "β", "β + c", "τa", "τb", "τc", "q1", "q2", "q3", "q4", "q5",
                    "θ1", "θ2"):
        assert f"{channel} A" in labels and f"{channel} B" in labels, labels
    save_screenshot(page, tmp_path, "console_compare_sessions.png")


def test_a_session_and_its_rerun_chosen_in_the_dropdowns(served: Served, page: Any,
                                                         tmp_path: Path) -> None:
    served.http.post("/api/replay/resim", json={"session": ADAPTIVE,
                                                "set": ["beta_mN=50"]}).raise_for_status()
    page.goto(f"{served.url}/compare")
    wait_for(lambda: page.locator("#pick-a option").count() == 2, 20, what="the sessions")
    page.select_option("#pick-a", ADAPTIVE)
    page.select_option("#pick-b", "rerun")
    page.click("#compare")
    data = shown(page)
    assert page.evaluate("window.location.search") == f"?a={ADAPTIVE}&rerun=1"
    recorded, rerun = data["runs"]
    resim = served.http.get("/api/replay/resim").json()
    assert rerun["kind"] == "rerun" and rerun["metrics"] == resim["rerun"]
    assert metric_cells(page, "β / c / l_r")[1].startswith("50 / ")
    assert metric_cells(page, "mean |τ| (mN)") == [
        f"{recorded['metrics']['mean_force_mN']:.1f}", f"{resim['rerun']['mean_force_mN']:.1f}"]
    assert "re-run of " + ADAPTIVE in page.locator("#runs").inner_text()
    # The re-run's beta line is its own: 50 mN, where A's is the recorded one.
    assert set(rerun["traces"]["columns"]["beta"]) == {50.0}
    assert set(recorded["traces"]["columns"]["beta"]) != {50.0}
    save_screenshot(page, tmp_path, "console_compare.png", readme=True)


def test_a_pair_that_cannot_be_compared_says_why(served: Served, page: Any) -> None:
    page.goto(f"{served.url}/compare?a={FIXED}&rerun=1")
    wait_for(lambda: page.evaluate("window.rcmCompare.status") == "error", 30,
             what="the refusal")
    assert "re-simulate it first" in page.locator("#status").inner_text()


def test_the_console_panel_leads_to_the_comparison(served: Served, browser: Any,
                                                   tmp_path: Path) -> None:
    """From the console: the chosen session's download and compare links, and after a
    re-simulation from the panel, "Compare with re-run" opens the full comparison."""
    def sessions_panel(panel: Any) -> Any:
        return panel.get_by_role("button", name="Start recording")

    served.http.post("/api/replay/stop").raise_for_status()
    with console_page_in(browser, served.url + "/", sessions_panel) as page:
        frame = scene_frame(page)
        download = frame.get_by_role("link", name=re.compile(r"^Download "))
        download.wait_for(timeout=10000)
        chosen = download.inner_text().removeprefix("Download ").removesuffix(".mcap")
        assert chosen in (FIXED, ADAPTIVE)
        assert download.get_attribute("href") == f"/api/sessions/{chosen}/download"
        fetched = served.http.get(download.get_attribute("href"))
        assert fetched.status_code == 200 and fetched.content.startswith(b"\x89MCAP")
        compare = frame.get_by_role("link", name="Compare with another session")
        assert compare.get_attribute("href") == f"/compare?a={chosen}"
        assert compare.get_attribute("target") == "_blank"

        # The re-simulation inputs show the chosen session's values, not zeros.
        frame.get_by_text("Re-simulate", exact=True).first.click()  # open the folder
        beta = panel_input(page, "beta (re-run, mN)")
        beta.wait_for(timeout=10000)
        wait_for(lambda: beta.input_value() == "100", 10, what="the recorded beta")
        beta.fill("40")
        beta.press("Enter")
        button = frame.get_by_role("button", name="Re-simulate", exact=True)
        button.scroll_into_view_if_needed()
        button.click()
        wait_for(lambda: (r := served.http.get("/api/replay/resim").json())["status"]
                 == "done" and r["changes"] == {"beta_mN": 40.0}, 60,
                 what="the re-simulation")
        link = frame.get_by_role("link", name="Compare with re-run")
        link.wait_for(timeout=10000)
        # The panel's own table shows both runs' force numbers (a bare | of "mean |tau|"
        # once ended the cell, as viser renders markdown).
        resim = served.http.get("/api/replay/resim").json()
        row = frame.locator("tr", has=frame.locator("td", has_text="mean |tau| (mN)"))
        assert row.locator("td").all_inner_texts() == [
            "mean |tau| (mN)", f"{resim['original']['mean_force_mN']:.0f}",
            f"{resim['rerun']['mean_force_mN']:.0f}"]
        assert link.get_attribute("href") == f"/compare?a={chosen}&rerun=1"
        save_screenshot(page, tmp_path, "console_panel_compare_link.png")
        with page.context.expect_page() as opened:
            link.click()
        comparison = opened.value
        data = shown(comparison)
        assert data["runs"][1]["kind"] == "rerun"
        assert data["runs"][1]["changes"] == {"beta_mN": 40.0}
        assert metric_cells(comparison, "mean |τ| (mN)")[1] == \
            f"{data['runs'][1]['metrics']['mean_force_mN']:.1f}"
