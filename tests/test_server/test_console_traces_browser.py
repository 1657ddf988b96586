"""The console's traces as instruments and its event log, in headless Chromium as a
user drives them: hover read-out, drag zoom and double-click reset across the four
charts, pause, CSV export of what is shown, the force limit's line, event markers and
the event log's rows (a repeated clamp's row counted in place)."""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import pytest
from support.browser import (
    BROWSER_TESTS,
    api,
    scene_frame,
    slider_thumb,
    wait_for,
)
from support.cli import RunningConsole

pytestmark = BROWSER_TESTS


@pytest.fixture(autouse=True)
def live_view(page: Any) -> Iterator[None]:
    """Each test starts on the live traces (a few samples on them), the beta band, the
    cursor off them."""
    if page.evaluate("window.rcmConsole.view.paused"):
        page.locator("#traces-pause").click()
    wait_for(lambda: page.evaluate("window.rcmConsole.columns.t.length") > 50,
             what="a few samples on the traces")
    page.locator("#traces-ymode").select_option("band")
    page.mouse.move(5, 5)
    yield


def over(page: Any, chart: str) -> Any:
    return page.locator(f"#{chart} .u-over")


def drag_across(page: Any, chart: str, start: float, end: float) -> None:
    box = over(page, chart).bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + start * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + end * box["width"], y, steps=8)
    page.mouse.up()


def x_ranges(page: Any) -> list[tuple[float, float]]:
    return [(r["xMin"], r["xMax"]) for r in page.evaluate("window.rcmConsole.traceRanges()")]


def test_hover_reads_every_series_of_every_chart_at_the_cursor(page: Any) -> None:
    page.locator("#traces-pause").click()  # still data under the cursor
    box = over(page, "trace-force").bounding_box()
    for fraction in (0.45, 0.5):
        over(page, "trace-force").hover(position={"x": box["width"] * fraction,
                                                  "y": box["height"] * 0.5})
    for chart in ("trace-force", "trace-abc", "trace-q", "trace-theta"):
        values = wait_for(lambda c=chart: (v := page.locator(
            f"#{c} .u-legend .u-series:not(.u-off):not(:first-child) .u-value")
            .all_inner_texts())
            and all(t.strip() not in ("", "–") for t in v) and v,
            what=f"the values at the cursor in {chart}: " + str(page.locator(
                f"#{chart} .u-legend").all_inner_texts()))
        assert all(float(t) == float(t) for t in values)
    # One cursor: the four charts read the same sample, whose time the |τ| legend shows.
    times = page.evaluate("window.rcmConsole.charts.map((c) => "
                          "c.plot.data[0][c.plot.cursor.idx])")
    assert len(set(times)) == 1
    shown = page.locator("#trace-force .u-legend .u-series").first.locator(".u-value")
    assert float(shown.inner_text()) == pytest.approx(times[0], abs=0.005)


def test_drag_zooms_all_four_charts_and_double_click_resets(page: Any) -> None:
    full = x_ranges(page)[0]
    drag_across(page, "trace-abc", 0.3, 0.6)
    zoomed = x_ranges(page)
    assert len(set(zoomed)) == 1, zoomed  # the four charts agree
    lo, hi = zoomed[0]
    assert full[0] < lo < hi < full[1] and hi - lo < 0.5 * (full[1] - full[0])
    assert page.evaluate("window.rcmConsole.view.paused")  # a zoom freezes the view
    time.sleep(0.3)
    assert x_ranges(page)[0] == zoomed[0]
    over(page, "trace-q").dblclick()
    reset = x_ranges(page)
    assert len(set(reset)) == 1 and reset[0][1] - reset[0][0] > 1.5 * (hi - lo)


def test_pause_freezes_the_view_while_the_stream_is_kept_and_resume_catches_up(
        page: Any) -> None:
    page.locator("#traces-pause").click()
    assert page.locator("#traces-paused").is_visible()
    drawn = page.evaluate("window.rcmConsole.charts[0].plot.data[0].at(-1)")
    live = page.evaluate("window.rcmConsole.columns.t.at(-1)")
    wait_for(lambda: page.evaluate("window.rcmConsole.columns.t.at(-1)") > live + 0.3,
             what="the stream to go on while paused")
    assert page.evaluate("window.rcmConsole.charts[0].plot.data[0].at(-1)") == drawn
    page.locator("#traces-pause").click()
    assert page.locator("#traces-pause").inner_text() == "Pause"
    wait_for(lambda: page.evaluate("window.rcmConsole.charts[0].plot.data[0].at(-1)")
             > drawn + 0.3, what="the view to catch up")


def test_csv_export_of_the_zoomed_traces_has_the_samples_shown(page: Any) -> None:
    drag_across(page, "trace-force", 0.2, 0.7)
    lo, hi = x_ranges(page)[0]
    shown = page.evaluate("""([lo, hi]) => {
        const plot = window.rcmConsole.charts[0].plot;
        const out = [];
        plot.data[0].forEach((t, i) => { if (t >= lo && t <= hi) out.push([t, plot.data[1][i]]); });
        return out; }""", [lo, hi])
    assert len(shown) > 10
    with page.expect_download() as info:
        page.locator("#traces-csv").click()
    download = info.value
    assert download.suggested_filename.endswith(".csv")
    rows = list(csv.reader(io.StringIO(Path(download.path()).read_text(encoding="utf-8"))))
    header, body = rows[0], rows[1:]
    assert header[:4] == ["t (s)", "|τ| (mN)", "β (mN)", "β + c (mN)"]
    assert {"θ1 (rad)", "q5 (mm)", "τa (mN)"} <= set(header)
    assert [(float(r[0]), float(r[1])) for r in body] == [(t, v) for t, v in shown]


def test_the_force_limit_is_a_line_on_the_force_chart(console: RunningConsole,
                                                       page: Any) -> None:
    limit = api(console.url, "/api/state")["safety"]["limits"]["force_limit_mN"]
    band = page.evaluate("window.rcmConsole.traceRanges()[0]")
    assert band["max"] < limit  # the beta band: the limit is above it, noted at the top
    page.locator("#traces-ymode").select_option("full")
    line = wait_for(lambda: (x := page.evaluate("window.rcmConsole.forceLimitLine"))
                    and x["drawn"] and x, what="the limit line")
    assert line["limit_mN"] == limit
    pixel = page.evaluate("""(y) => {
        const u = window.rcmConsole.charts[0].plot;
        const x = u.bbox.left + u.bbox.width / 2;
        return Array.from(u.ctx.getImageData(x, Math.round(y * devicePixelRatio), 1, 1).data);
        }""", line["y_px"])
    assert pixel[0] > 180 and pixel[1] < 90 and pixel[2] < 90, pixel  # red
    page.locator("#traces-ymode").select_option("log")
    assert page.evaluate("window.rcmConsole.charts[0].plot.scales.y.distr") == 3


def test_an_eye_rotation_from_the_panel_is_a_marker_and_a_log_row_with_its_source(
        page: Any) -> None:
    scene_frame(page).get_by_role("button", name="Rotate eye").click()
    row = page.locator('#event-list li[data-kind="eye-rotation"]').first
    row.wait_for(timeout=10000)
    assert row.locator(".event-source").inner_text() == "panel"
    assert "rad" in row.locator(".event-text").inner_text()
    t_s = float(row.locator(".event-t").inner_text().removeprefix("t "))
    marks = wait_for(lambda: [m for m in page.evaluate("window.rcmConsole.markersDrawn")[0]
                              if m["kind"] == "eye-rotation"], what="the eye-rotation marker")
    assert abs(marks[-1]["t_s"] - t_s) < 0.01


def test_arrow_keys_on_a_panel_slider_move_it_and_not_the_camera(
        console: RunningConsole, page: Any) -> None:
    # viser's camera listens for its keys on the scene's document (bubbling): a listener
    # there stands for it.
    page.evaluate("""() => {
        const doc = document.getElementById("scene").contentWindow.document;
        window.sceneDocumentKeys = [];
        doc.addEventListener("keydown", (e) => window.sceneDocumentKeys.push(e.code));
        }""")
    before = api(console.url, "/api/params")["beta_mN"]
    thumb = slider_thumb(page, "beta (mN)")
    thumb.focus()
    thumb.press("ArrowRight")
    thumb.press("ArrowLeft")
    thumb.press("ArrowRight")
    wait_for(lambda: api(console.url, "/api/params")["beta_mN"] != before,
             what="the slider to move beta")
    assert page.evaluate("window.sceneDocumentKeys") == []
    assert api(console.url, "/api/master")["theta1_rad_s"] == 0.0
    api(console.url, "/api/params", {"beta_mN": before}, method="PUT")
    # Off the sliders the scene's keys still reach its document (the camera's W, ...).
    scene_frame(page).locator("canvas[data-engine]").click(position={"x": 400, "y": 300})
    page.keyboard.press("KeyA")
    assert page.evaluate("window.sceneDocumentKeys") == ["KeyA"]


def test_a_keyboard_motion_refused_during_an_e_stop_says_so_on_the_page(
        console: RunningConsole, page: Any) -> None:
    api(console.url, "/api/estop", {})
    try:
        page.locator("#traces-csv").focus()
        page.evaluate("document.activeElement.blur()")
        page.keyboard.down("ArrowRight")
        page.keyboard.up("ArrowRight")
        refusal = page.locator("#refusal")
        refusal.wait_for(state="visible", timeout=5000)
        assert "emergency stop" in refusal.inner_text()
        assert refusal.bounding_box()["width"] > 100  # not squeezed out of the footer
    finally:
        api(console.url, "/api/estop/reset", {})


def test_a_replay_shows_its_events_on_the_timeline_and_its_clock_in_twin_time(
        console: RunningConsole, page: Any) -> None:
    api(console.url, "/api/recording/start", {"label": "marks"})
    api(console.url, "/api/eye-rotation", {"angle_rad": 0.05, "axis": [0, 1, 0],
                                           "duration_s": 0.2})
    time.sleep(1.0)
    session = api(console.url, "/api/recording/stop", {})["last"]["id"]
    api(console.url, "/api/replay/start", {"session": session})
    try:
        tick = page.locator('#replay-marks .replay-mark[data-kind="eye-rotation"]')
        tick.wait_for(timeout=10000)
        assert "eye rotation 0.050 rad" in tick.get_attribute("title")
        row = page.locator('#event-list li[data-kind="eye-rotation"]')
        assert row.count() == 1 and row.locator(".event-source").inner_text() == "api"
        end_t_s = api(console.url, "/api/replay")["end_t_s"]
        clock = page.locator("#replay-clock").inner_text()
        assert clock.startswith("t ") and clock.endswith(f"/ {end_t_s:.2f} s")
        # The same twin time as the traces' axis: the replayed sample is their last.
        shown = float(clock.split()[1])
        assert abs(page.evaluate("window.rcmConsole.columns.t.at(-1)") - shown) < 0.02
    finally:
        api(console.url, "/api/replay/stop", {})


def test_the_replay_timeline_reads_and_seeks_in_twin_time_across_a_reset(
        console: RunningConsole, page: Any) -> None:
    """Twin time falls back at a reset: the timeline shows the runs one after the
    other, reads the twin time of its place (and the run), seeks to a twin time in the
    run after the reset, and places each event marker at its twin time in its run."""
    url = console.url
    api(url, "/api/recording/start", {"label": "runs"})
    rotation = {"angle_rad": 0.05, "axis": [0, 1, 0], "duration_s": 0.2}
    wait_for(lambda: api(url, "/api/state")["t_s"] > 1.0, what="a second of twin time")
    api(url, "/api/eye-rotation", rotation)
    time.sleep(1.0)
    api(url, "/api/reset", {})
    time.sleep(1.5)
    api(url, "/api/eye-rotation", rotation)
    time.sleep(1.0)
    session = api(url, "/api/recording/stop", {})["last"]["id"]
    replay = api(url, "/api/replay/start", {"session": session})
    try:
        first, second = replay["runs"]
        assert second["timeline_s"] > first["timeline_s"] and second["t_s"] < 1.0
        timeline = page.locator("#replay-time")
        wait_for(lambda: float(timeline.get_attribute("max")) == replay["timeline_end_s"],
                 what="the timeline's end in twin time")
        assert float(timeline.get_attribute("min")) == replay["timeline_start_s"]

        # Half a second into the run after the reset.
        timeline.fill(str(second["timeline_s"] + 0.5))
        seeked = wait_for(lambda: (r := api(url, "/api/replay"))["run"] == 2 and r,
                          what="the seek into the second run")
        assert abs(seeked["t_s"] - (second["t_s"] + 0.5)) < 0.02
        wait_for(lambda: "run 2/2" in page.locator("#replay-clock").inner_text(),
                 what="the clock to say which run")
        clock = page.locator("#replay-clock").inner_text()
        assert clock.startswith(f"t {seeked['t_s']:.2f} / {seeked['end_t_s']:.2f} s"), clock
        assert timeline.get_attribute("aria-valuetext").endswith("(run 2 of 2)")
        assert abs(float(timeline.get_attribute("aria-valuetext").split()[2])
                   - seeked["t_s"]) < 0.02

        # The markers: each eye rotation at its twin time in its run.
        ticks = page.locator('#replay-marks .replay-mark[data-kind="eye-rotation"]')
        wait_for(lambda: ticks.count() == 2, what="both eye rotations on the timeline")
        span = replay["timeline_end_s"] - replay["timeline_start_s"]
        runs = [first, second]
        entries = [e for e in api(url, "/api/replay/events")["events"]
                   if e["kind"] == "eye-rotation"]
        for k, (entry, run) in enumerate(zip(entries, runs, strict=True)):
            expected_s = run["timeline_s"] + entry["t_s"] - run["t_s"]
            assert abs(entry["timeline_s"] - expected_s) < 0.02, (entry, run)
            left = float(ticks.nth(k).evaluate("(el) => el.style.left").removesuffix("%"))
            assert abs(left - 100 * (expected_s - replay["timeline_start_s"]) / span) < 0.5
    finally:
        api(url, "/api/replay/stop", {})


EVENTS_URL = re.compile(r"/api/events\?since=\d+$")


def test_a_repeated_clamp_is_one_row_that_counts(console: RunningConsole,
                                                 page: Any) -> None:
    """The server counts a clamp that keeps re-starting on a new entry standing for the
    old one (`replaces`): the page shows it in the old one's place. The log's answers
    are the server's form, made here (a real clamp flapping needs a robot)."""
    first = {"seq": 10**6, "kind": "safety-clamp", "t_s": 1.0, "wall_s": time.time(),
             "source": "supervisor", "text": "clamp joint-speed",
             "data": {"reasons": ["joint-speed"], "detail": "q1"}}
    second = {**first, "seq": first["seq"] + 1, "text": "clamp joint-speed ×2 (to t 1.2)",
              "data": {**first["data"], "count": 2, "last_t_s": 1.2}, "replaces": first["seq"]}
    shown_first = []

    def answer(route: Any) -> None:
        since = int(parse_qs(urlparse(route.request.url).query)["since"][0])
        newer = [e for e in (first, second) if e["seq"] > since
                 and (e is first or shown_first)]
        route.fulfill(json={"seq": newer[-1]["seq"] if newer else max(since, first["seq"]),
                            "events": newer[-1:]})

    rows = page.locator('#event-list li[data-kind="safety-clamp"]')
    page.route(EVENTS_URL, answer)
    try:
        api(console.url, "/api/reset-learning", {})  # a new entry: the page asks for it
        rows.first.wait_for(timeout=10000)
        assert rows.count() == 1 and rows.first.locator(".event-text").inner_text() == \
            "clamp joint-speed"
        shown_first.append(True)
        wait_for(lambda: rows.first.locator(".event-text").inner_text() == second["text"],
                 what="the counted clamp")
        assert rows.count() == 1
    finally:
        page.unroute(EVENTS_URL)
