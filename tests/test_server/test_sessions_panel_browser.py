"""The panel's sessions folders (`server.web.sessions_panel`) in headless Chromium: the
re-simulation inputs before and after a session is chosen, and deleting a session
(asked first, refused while it is replayed)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from support.browser import BROWSER_TESTS, console_page, scene_frame, wait_for
from support.console import Served, served_console
from support.sessions import hand_driven_session, scripted_session

pytestmark = BROWSER_TESTS


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served_console(tmp_path_factory.mktemp("sessions"), token=None) as served:
        yield served


@pytest.fixture(scope="module")
def page(served: Served) -> Iterator[Any]:
    def sessions_panel(panel: Any) -> Any:
        return panel.get_by_role("button", name="Start recording")

    with console_page(served.url + "/", sessions_panel) as page:
        scene_frame(page).get_by_text("Re-simulate", exact=True).first.click()  # open it
        yield page


def button(page: Any, name: str) -> Any:
    return scene_frame(page).get_by_role("button", name=name, exact=True)


def click(page: Any, name: str) -> None:
    target = button(page, name)
    target.scroll_into_view_if_needed()
    target.click()


def panel_input(page: Any, label: str) -> Any:
    frame = scene_frame(page)
    return frame.locator("label").get_by_text(label, exact=True)


def chosen_session(page: Any) -> str:
    link = scene_frame(page).get_by_role("link", name=re.compile(r"^Download "))
    link.wait_for(timeout=10000)
    return link.inner_text().removeprefix("Download ").removesuffix(".mcap")


def test_the_resim_inputs_show_the_chosen_sessions_values(served: Served, page: Any) -> None:
    frame = scene_frame(page)
    # No session yet: no values to show, and nothing that reads as beta 0.
    frame.get_by_text("Choose a session in Sessions").wait_for(timeout=10000)
    assert not panel_input(page, "beta (re-run, mN)").is_visible()
    assert not button(page, "Re-simulate").is_visible()

    # A session appears (the hand-driven one starts at beta 100, c 100, l_r 1).
    hand_driven_session(served.console.sessions_dir / "20250101-110000-live.mcap")
    click(page, "Refresh list")
    assert chosen_session(page) == "20250101-110000-live"
    label = panel_input(page, "beta (re-run, mN)")
    label.wait_for(timeout=10000)
    values = {name: frame.locator(f'[id="{panel_input(page, name).get_attribute("for")}"]')
              for name in ("beta (re-run, mN)", "c (re-run, mN)", "l_r (re-run)")}
    wait_for(lambda: {k: v.input_value() for k, v in values.items()} == {
        "beta (re-run, mN)": "100", "c (re-run, mN)": "100", "l_r (re-run)": "1"}, 10,
        what="the recorded values")
    assert not frame.get_by_text("Choose a session in Sessions").is_visible()


def test_delete_asks_first_and_is_refused_while_replayed(served: Served, page: Any) -> None:
    directory = served.console.sessions_dir
    scripted_session(directory / "20250101-120000-fixed.mcap", "fixed")
    click(page, "Refresh list")
    chosen = chosen_session(page)
    path = directory / f"{chosen}.mcap"

    # Asked, then kept.
    click(page, "Delete session…")
    scene_frame(page).get_by_text(f"Delete {chosen} for good?").wait_for(timeout=10000)
    click(page, "Keep it")
    wait_for(lambda: button(page, "Delete session…").is_visible(), 10, what="the question gone")
    assert not button(page, "Yes, delete it").is_visible() and path.exists()

    # Refused while replayed: the file stays.
    click(page, "Replay session")
    wait_for(lambda: served.http.get("/api/replay").json()["session"] == chosen, 10,
             what="the replay")
    click(page, "Delete session…")
    scene_frame(page).get_by_text("is being replayed").wait_for(timeout=10000)
    assert path.exists() and not button(page, "Yes, delete it").is_visible()
    refused = served.http.delete(f"/api/sessions/{chosen}")
    assert refused.status_code == 409 and path.exists()

    # Deleted once the replay is left and the operator confirms.
    click(page, "Leave replay (back to live)")
    wait_for(lambda: not served.http.get("/api/replay").json()["active"], 10)
    click(page, "Delete session…")
    click(page, "Yes, delete it")
    wait_for(lambda: not path.exists(), 10, what="the file removed")
    scene_frame(page).get_by_text(f"Deleted session {chosen}").wait_for(timeout=10000)
    listed = [s["id"] for s in served.http.get("/api/sessions").json()["sessions"]]
    assert chosen not in listed and len(listed) == 1
    wait_for(lambda: chosen_session(page) != chosen, 10, what="the list without it")
