"""A panel button that acts on its second click: the first click, in one browser, turns
its label there into "Click again: ..." for CONFIRM_WINDOW_S; a second click from the
same browser within that time acts, any other click starts over. No overlay (a modal
would cover the panel's emergency stop, which never asks for confirmation).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import viser
from viser._messages import GuiUpdateMessage

from server.web.viser_loop import ViserLoop

CONFIRM_WINDOW_S = 4.0


def confirm_label(label: str) -> str:
    """What the button says in the browser that clicked it once."""
    return f"Click again: {label.lower()}"


class ConfirmClick:
    """The click handler of `button` (a shared panel button): `act` runs on a click
    from a browser that clicked it within the last CONFIRM_WINDOW_S (or on a click
    the server makes, which has no browser). The label changes in the clicking
    browser only (a `GuiUpdateMessage` on its connection, as `PanelAccess` sends its
    `disabled`), and comes back after the window."""

    def __init__(self, server: viser.ViserServer, button: Any, viser_loop: ViserLoop,
                 act: Callable[[], None]) -> None:
        self.server = server
        self.button = button
        self.viser = viser_loop
        self.act = act
        self._lock = threading.Lock()
        self._armed_until: dict[int, float] = {}  # client id -> monotonic deadline
        button.on_click(self._clicked)

    def _clicked(self, event: viser.GuiEvent) -> None:
        client = event.client
        if client is None:
            self.act()
            return
        now = time.monotonic()
        with self._lock:
            armed = self._armed_until.pop(client.client_id, 0.0) > now
            if not armed:
                self._armed_until[client.client_id] = now + CONFIRM_WINDOW_S
        if armed:
            self._send_label(client, self.button.label)
            self.act()
            return
        self._send_label(client, confirm_label(self.button.label))
        self.viser.post(self.viser.loop.call_later, CONFIRM_WINDOW_S, self._expire, client)

    def _expire(self, client: viser.ClientHandle) -> None:
        """On viser's loop, CONFIRM_WINDOW_S after a first click: the label back, unless
        the browser clicked again meanwhile and armed a later window."""
        with self._lock:
            deadline = self._armed_until.get(client.client_id)
            if deadline is not None and deadline > time.monotonic():
                return
            self._armed_until.pop(client.client_id, None)
        self._send_label(client, self.button.label)

    def _send_label(self, client: viser.ClientHandle, label: str) -> None:
        """`label` on the button in one browser (none if it has gone meanwhile)."""
        def send() -> None:
            if client.client_id in self.server.get_clients():
                client._websock_connection.queue_message(
                    GuiUpdateMessage(self.button._impl.uuid, {"label": label}))
        self.viser.run(send)
