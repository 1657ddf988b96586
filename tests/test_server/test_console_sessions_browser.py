"""Sessions end to end in headless Chromium (Debian's package, driven by Playwright):
record a short session from the panel (with an eye rotation), stop, replay it, scrub the
page's timeline, check that the page says REPLAY and that its traces show the recording,
re-simulate with another beta from the panel and see the re-run's |tau| overlaid."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.browser import BROWSER_TESTS, api, console_page, scene_frame, wait_for
from support.cli import RunningConsole

pytestmark = BROWSER_TESTS


@pytest.fixture(scope="module")
def page(console: RunningConsole) -> Iterator[Any]:
    def sessions_panel(panel: Any) -> Any:
        return panel.get_by_role("button", name="Start recording")

    with console_page(console.url, sessions_panel) as page:
        yield page


def click(page: Any, name: str) -> None:
    button = scene_frame(page).get_by_role("button", name=name, exact=True)
    button.scroll_into_view_if_needed()
    button.click()


def panel_input(page: Any, label: str) -> Any:
    """The input of the panel control labelled `label` (viser labels the input)."""
    frame = scene_frame(page)
    target = frame.locator("label").get_by_text(label, exact=True).get_attribute("for")
    return frame.locator(f'[id="{target}"]')


def test_record_replay_scrub_and_resimulate_in_the_browser(
        console: RunningConsole, page: Any, tmp_path: Path) -> None:
    url = console.url
    api(url, "/api/params", {"strategy": "adaptive"}, method="PUT")

    # Record from the panel: the button, the file name and the elapsed time.
    click(page, "Start recording")
    recording = wait_for(lambda: (r := api(url, "/api/recording"))["recording"] and r,
                         what="the recording to start")
    # The motion starts inside the recording, so that the re-run's beta acts on it: a
    # master set before a slow click had driven theta1 to its joint limit before the
    # recording began, and a robot held at a limit is the same under every beta.
    api(url, "/api/master", {"theta1_rad_s": 0.05, "insertion_mm_s": 0.1})
    scene_frame(page).get_by_text(recording["file"]).wait_for(timeout=10000)
    wait_for(lambda: page.locator("#chip-rec").is_visible(), what="the REC chip")
    click(page, "Rotate eye")
    wait_for(lambda: api(url, "/api/recording")["elapsed_s"] > 3.0, 20,
             what="three seconds of recording")
    shown = scene_frame(page).locator("p", has_text=recording["file"]).inner_text()
    elapsed = re.search(r"Recording \S+ · ([0-9.]+) s · (\d+) samples", shown)
    assert elapsed and float(elapsed.group(1)) > 0 and int(elapsed.group(2)) > 0, shown
    click(page, "Stop recording")
    last = wait_for(lambda: (r := api(url, "/api/recording"))["last"] and r["last"],
                    what="the recording to stop")
    assert last["file"] == recording["file"] and last["error"] is None
    session_id = last["id"]
    assert api(url, f"/api/sessions/{session_id}")["events"]["eye-rotation"] == 1

    # Replay it: the newest session is the one the panel offers first.
    click(page, "Replay session")
    replay = wait_for(lambda: (r := api(url, "/api/replay"))["active"] and r,
                      what="the replay to start")
    assert replay["session"] == session_id
    wait_for(lambda: session_id in page.locator("#replay-label").inner_text(),
             what="the REPLAY label")
    assert page.locator("#replay-label").inner_text().startswith("REPLAY")
    assert page.evaluate("document.body.classList.contains('replaying')")
    scene_frame(page).get_by_text(f"REPLAY of session {session_id}").wait_for(timeout=10000)

    # Scrub: the page's timeline (twin time) to the middle of the session.
    middle = round((replay["timeline_start_s"] + replay["timeline_end_s"]) / 2, 2)
    page.locator("#replay-time").fill(str(middle))
    seeked = wait_for(lambda: (r := api(url, "/api/replay"))["timeline_s"] is not None
                      and abs(r["timeline_s"] - middle) < 0.05 and r,
                      what="the replay to seek")
    trace = api(url, f"/api/replay/trace?until_index={seeked['index']}")["columns"]

    # The traces show the recording up to the replayed sample, as it looked live.
    def page_columns() -> dict[str, list[Any]]:
        return page.evaluate("({t: window.rcmConsole.columns.t,"
                             " norm: window.rcmConsole.columns.norm})")

    wait_for(lambda: page_columns()["t"][-1:] == trace["t"][-1:], 10,
             what="the traces to end at the replayed sample")
    shown = page_columns()
    assert shown["t"] == trace["t"] and shown["norm"] == trace["norm"]
    assert page.evaluate("window.rcmConsole.latest.replay.index") == seeked["index"]

    # The live twin holds still and the keyboard master is off during the replay.
    page.locator("header .brand").click()
    page.keyboard.down("ArrowRight")
    time.sleep(0.3)
    page.keyboard.up("ArrowRight")
    assert api(url, "/api/master")["theta1_rad_s"] == 0.0

    # Re-simulate with another beta from the panel: the re-run's |tau| is overlaid.
    scene_frame(page).get_by_text("Re-simulate", exact=True).first.click()  # open the folder
    beta = panel_input(page, "beta (re-run, mN)")
    beta.scroll_into_view_if_needed()
    beta.fill("20")
    beta.press("Enter")
    click(page, "Re-simulate")
    resim = wait_for(lambda: (r := api(url, "/api/replay/resim"))["status"] == "done" and r,
                     60, what="the re-simulation")
    assert resim["changes"] == {"beta_mN": 20.0} and resim["identical"] is False, json.dumps(resim)
    wait_for(lambda: page.evaluate(
        "window.rcmConsole.columns.rerun.filter((v) => v != null).length") > 10, 10,
        what="the re-run trace")
    assert "β 20" in page.locator("#resim-note").inner_text()
    scene_frame(page).get_by_text(f"Re-run of {session_id}").wait_for(timeout=10000)
    shot = tmp_path / "console-replay-resim.png"
    page.screenshot(path=str(shot))
    print(f"\nscreenshot: {shot}")

    # Leave the replay from the page: live again.
    page.locator("#replay-leave").click()
    wait_for(lambda: not page.evaluate("document.body.classList.contains('replaying')"),
             what="the page to be live again")
    assert not api(url, "/api/replay")["active"]
    wait_for(lambda: page.evaluate("window.rcmConsole.latest.replay") is None,
             what="live states on the stream")


def test_the_server_logged_no_errors(console: RunningConsole, page: Any) -> None:
    log = console.stderr_path.read_text()
    assert "Traceback" not in log and "ERROR" not in log, log
