"""The viser panel with an operator token: viewers see the controls disabled and cannot
change anything whatever they send; the right token unlocks one browser only; the
emergency stop works for everyone. Headless viser clients through the console's proxy,
against a console served in this process."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import pytest
from support.console import (
    TOKEN,
    Served,
    ViserTestClient,
    known_clients,
    panel_widgets,
    served_console,
    wait_for,
)

from controller.requests import EStopReset, SetParams
from server.web.auth import MAX_WRONG_TOKENS
from server.web.panel_access import (
    OPERATOR_TEXT,
    PANEL_RETRY_DELAY_S,
    VIEWER_TEXT,
    WRONG_TOKEN_TEXT,
)


@pytest.fixture
def events(served: Served) -> Iterator[list[tuple[str, dict[str, Any]]]]:
    """Every change the loop applies while the test runs."""
    seen: list[tuple[str, dict[str, Any]]] = []

    def listener(kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        seen.append((kind, data))

    served.console.loop.add_event_listener(listener)
    yield seen
    served.console.loop.remove_event_listener(listener)
    loop = served.console.loop
    loop.request(EStopReset(source="test")).result(5)
    beta_mN = served.console.scenario.controller.beta_mN
    loop.request(SetParams({"beta_mN": beta_mN}, source="test")).result(5)


def handle_by_label(served: Served, label: str) -> Any:
    gui = served.console.viser_server.gui  # type: ignore[union-attr]
    matches = [h for h in gui._gui_input_handle_from_uuid.values() if h.label == label]
    assert len(matches) == 1, (label, [h.label for h in matches])
    return matches[0]


def connect(served: Served) -> tuple[ViserTestClient, Any]:
    known = known_clients(served.console)
    client = ViserTestClient(served.ws_url)
    return client, panel_widgets(served.console, known)


def settle() -> None:
    """Long enough for viser to take a message and run (or not run) its callbacks."""
    time.sleep(0.6)


def test_every_control_but_the_estop_is_locked_for_a_new_browser(served: Served) -> None:
    scene = served.console.scene
    assert scene is not None
    access = scene.panel.panel_access
    protected = {h._impl.uuid for h in access.protected}
    assert scene.panel.estop_button._impl.uuid not in protected
    for handle in (*scene.panel.param_controls.values(), *scene.panel.master_sliders,
                   scene.panel.estop_reset_button, scene.panel.pause_button, scene.panel.eye_angle,
                   handle_by_label(served, "Reset twin"),
                   handle_by_label(served, "Start recording")):
        assert handle._impl.uuid in protected, handle.label

    client, widgets = connect(served)
    try:
        assert widgets.note.content == VIEWER_TEXT and not widgets.operator
        # What the browser was told: disabled, for each protected control.
        wait_for(lambda: all(client.disabled_updates(uuid) for uuid in protected), 10,
                 "the locked state of every control")
        assert all(client.disabled_updates(uuid)[-1] is True for uuid in protected)
        assert client.disabled_updates(scene.panel.estop_button._impl.uuid) == []
    finally:
        client.close()


def test_a_locked_browser_changes_nothing_whatever_it_sends(
        served: Served, events: list[tuple[str, dict[str, Any]]]) -> None:
    scene = served.console.scene
    assert scene is not None
    beta = scene.panel.param_controls["beta_mN"]
    beta_before = float(beta.value)
    params_before = served.console.loop.status.params
    client, _ = connect(served)
    try:
        client.set_value(beta, beta_before + 77.0)        # a slider it cannot touch
        client.set_value(scene.panel.master_sliders[0], 0.05)   # the virtual master
        for _ in range(2):  # a confirmed reset
            client.set_value(handle_by_label(served, "Reset twin"), True)
        client.set_value(handle_by_label(served, "Rotate eye"), True)
        client.set_value(scene.panel.pause_button, True)
        client.set_value(handle_by_label(served, "Start recording"), True)
        settle()
        assert events == []
        assert served.console.loop.status.params == params_before
        assert not served.console.recording.recording
        # The shared slider is put back for everyone, and the browser is told why.
        wait_for(lambda: float(beta.value) == beta_before, 5, "the slider put back")
        wait_for(lambda: client.received(
            lambda m: m.get("type") == "NotificationShowMessage"), 5, "a notification")

        # The emergency stop is open to everyone; releasing it is not.
        client.set_value(scene.panel.estop_button, True)
        wait_for(lambda: served.console.loop.status.estop, 5, "the e-stop")
        client.set_value(scene.panel.estop_reset_button, True)
        client.set_value(scene.panel.estop_reset_button, True)  # even confirmed
        settle()
        assert served.console.loop.status.estop
        assert [kind for kind, _ in events] == ["estop"]
    finally:
        client.close()


def test_the_token_unlocks_one_browser_only(
        served: Served, events: list[tuple[str, dict[str, Any]]],
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    scene = served.console.scene
    assert scene is not None
    beta = scene.panel.param_controls["beta_mN"]
    reset_uuid = scene.panel.estop_reset_button._impl.uuid
    operator, mine = connect(served)
    viewer, theirs = connect(served)
    try:
        # A wrong token: still locked, and a retry right away is ignored.
        operator.set_value(mine.field, "not-the-token")
        operator.set_value(mine.button, True)
        wait_for(lambda: mine.note.content == WRONG_TOKEN_TEXT, 5, "the wrong-token note")
        assert not mine.operator
        operator.set_value(mine.field, TOKEN)
        operator.set_value(mine.button, True)
        settle()
        assert not mine.operator
        time.sleep(PANEL_RETRY_DELAY_S)

        operator.set_value(mine.field, TOKEN)
        operator.set_value(mine.button, True)
        # The unlock sets the flag, then the controls, then the note (the panel's thread).
        wait_for(lambda: mine.operator and mine.note.content == OPERATOR_TEXT, 5, "the unlock")
        assert mine.field.value == ""
        assert not theirs.operator and theirs.note.content == VIEWER_TEXT
        wait_for(lambda: operator.disabled_updates(beta._impl.uuid)[-1:] == [False], 5,
                 "the operator's controls enabled")
        # "Reset E-stop" keeps its own state for the operator: disabled, no stop latched.
        assert operator.disabled_updates(reset_uuid)[-1] is True
        assert viewer.disabled_updates(beta._impl.uuid) == [True]

        operator.set_value(beta, 140.0)
        wait_for(lambda: served.console.loop.status.params.beta_mN == 140.0, 5,
                 "the operator's change")
        viewer.set_value(beta, 60.0)
        settle()
        assert served.console.loop.status.params.beta_mN == 140.0

        # While a stop is latched, "Reset E-stop" is enabled for the operator only.
        viewer.set_value(scene.panel.estop_button, True)
        wait_for(lambda: operator.disabled_updates(reset_uuid)[-1:] == [False], 5,
                 "Reset E-stop enabled for the operator")
        assert set(viewer.disabled_updates(reset_uuid)) == {True}
        operator.set_value(scene.panel.estop_reset_button, True)
        operator.set_value(scene.panel.estop_reset_button, True)  # confirmed
        wait_for(lambda: not served.console.loop.status.estop, 5, "the release")

        # Locking again.
        operator.set_value(mine.button, True)
        wait_for(lambda: not mine.operator, 5, "the lock")
        wait_for(lambda: operator.disabled_updates(beta._impl.uuid)[-1:] == [True], 5,
                 "the operator's controls disabled again")
        operator.set_value(beta, 170.0)
        settle()
        assert served.console.loop.status.params.beta_mN == 140.0
        kinds = [kind for kind, _ in events]
        assert kinds == ["params", "estop", "estop-reset"], kinds

        # The token went to no other browser and into no log line.
        assert not viewer.received(lambda m: TOKEN in repr(m))
        assert TOKEN not in caplog.text
    finally:
        operator.close()
        viewer.close()


def test_a_browser_that_leaves_is_forgotten(served: Served) -> None:
    client, widgets = connect(served)
    client.set_value(widgets.field, TOKEN)
    client.set_value(widgets.button, True)
    wait_for(lambda: widgets.operator, 5, "the unlock")
    access = served.console.scene.panel.panel_access  # type: ignore[union-attr]
    client_id = widgets.client.client_id
    client.close()
    wait_for(lambda: client_id not in access._clients, 10, "the client to be forgotten")
    assert not access.is_operator(widgets.client)


def test_without_a_token_nothing_is_locked(tmp_path: Any) -> None:
    with served_console(tmp_path, token=None) as served:
        scene = served.console.scene
        assert scene is not None
        assert scene.panel.panel_access.protected == []
        client = ViserTestClient(served.ws_url)
        try:
            wait_for(lambda: served.console.viser_clients() >= 1, 15, "the viser client")
            client.set_value(scene.panel.param_controls["beta_mN"], 123.0)
            wait_for(lambda: served.console.loop.status.params.beta_mN == 123.0, 5,
                     "the change")
            assert not client.received(lambda m: m.get("type") == "GuiUpdateMessage"
                                       and "disabled" in m.get("updates", {})
                                       and m["updates"]["disabled"] is True
                                       and m["uuid"] == scene.panel.param_controls["beta_mN"]
                                       ._impl.uuid)
        finally:
            client.close()


def test_guessing_over_many_panel_connections_is_limited_as_over_http(tmp_path: Any) -> None:
    """The attack: a new viser connection per guess had a retry delay of its own, and
    the panel's wrong tokens counted nowhere else: guessing was as fast as connecting."""
    with served_console(tmp_path) as served:
        for guess in range(MAX_WRONG_TOKENS):
            client, widgets = connect(served)
            try:
                client.set_value(widgets.field, f"guess-{guess:04}")
                client.set_value(widgets.button, True)
                wait_for(lambda w=widgets: w.note.content == WRONG_TOKEN_TEXT, 5,
                         "the wrong-token note")
            finally:
                client.close()
        client, widgets = connect(served)
        try:
            client.set_value(widgets.field, TOKEN)  # even the right one, for a while
            client.set_value(widgets.button, True)
            wait_for(lambda: "Too many wrong tokens" in widgets.note.content, 5,
                     "the too-many note")
            assert not widgets.operator and widgets.field.value == ""
        finally:
            client.close()
