"""The panel's controls locked for viewers, browser by browser, until the operator
token is entered in that browser's own widgets."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import viser
from viser._messages import GuiUpdateMessage

from server.web.auth import OperatorAccess
from server.web.viser_loop import ViserLoop

log = logging.getLogger(__name__)

# A wrong token typed into the panel: further attempts from that browser are ignored
# for this long, so the panel is no faster a way to guess than the API.
PANEL_RETRY_DELAY_S = 1.0
VIEWER_TEXT = ("**Viewing.** The controls are locked; the emergency stop works. "
               "Enter the operator token to unlock them in this browser.")


OPERATOR_TEXT = "**Operator.** The controls are unlocked in this browser."


WRONG_TOKEN_TEXT = "**Wrong token.** The controls stay locked."


TOO_MANY_TOKENS_TEXT = ("**Too many wrong tokens** in the panel; try again in {seconds} s. "
                        "The controls stay locked.")


# The panel's wrong tokens are counted together (TokenAttempts) under this name: every
# browser reaches viser through the console's proxy, and each new connection was a new
# browser with its own retry delay, so that guessing over many of them was unlimited.
PANEL_CLIENT = "viser panel"


class _ClientWidgets:
    """One browser's access widgets and state."""

    def __init__(self, client: viser.ClientHandle, note: Any, field: Any,
                 button: Any) -> None:
        self.client = client
        self.note = note
        self.field = field
        self.button = button
        self.operator = False
        self.next_attempt_s = 0.0


class PanelAccess:
    """Locks the controls of a viser panel for viewers, browser by browser.

    server: the viser server whose shared (server-scoped) panel is already built.
    access: the policy; with no token required this does nothing at all.
    open_controls: inputs that stay usable by everyone (the emergency stop).
    place_after: the access widgets (note, token field, unlock button) are shown just
    below this element of the panel.

    With a token, every other input of the shared panel shows disabled to everyone, and
    each browser gets its own note, token field and "Unlock controls" button (viser
    client-scoped elements: what one browser types is never sent to another). The
    right token enables the controls in that browser only; "Lock controls" or closing
    the page locks them again. The scene keeps setting `handle.disabled` as it needs
    (e.g. "Reset E-stop" while no stop is latched): unlocked browsers see that state,
    locked ones keep seeing the control disabled. Server side, the callbacks of a
    protected input run only for events from unlocked browsers or from the server
    itself, and a value that a locked browser managed to send anyway is put back.

    How, in viser 1.1 terms (the internals this relies on, all here): a shared input's
    `disabled` is one prop for every browser, so each protected handle's
    `_queue_update` is replaced by one that keeps `disabled` to itself and sends it,
    as a `GuiUpdateMessage` on their own connection, to unlocked browsers only; the
    callbacks in the handle's `_impl.update_cb` are wrapped by one guard. Inputs added
    to the shared panel later need `protect_new_controls()`.
    """

    def __init__(self, server: viser.ViserServer, access: OperatorAccess,
                 open_controls: Iterable[Any] = (), place_after: Any = None) -> None:
        self.server = server
        self.access = access
        self._open = {self._uuid(h) for h in open_controls}
        self._order = None if place_after is None else float(place_after.order)
        self._lock = threading.RLock()
        self._clients: dict[int, _ClientWidgets] = {}
        # Per protected input (by uuid): the handle, and the last value it accepted.
        self._handles: dict[str, Any] = {}
        self._accepted: dict[str, Any] = {}
        self._local = threading.local()
        # viser runs the callbacks below on its thread pool; what they change in the
        # panel is changed on viser's loop (`ViserLoop`).
        self.viser = ViserLoop(server)
        if access.required:
            self.protect_new_controls()
            server.on_client_connect(self._client_connected)
            server.on_client_disconnect(self._client_disconnected)

    @staticmethod
    def _uuid(handle: Any) -> str:
        return handle._impl.uuid

    def is_operator(self, client: viser.ClientHandle | None) -> bool:
        """Whether events from this client may change anything (None: the server)."""
        if client is None or not self.access.required:
            return True
        with self._lock:
            widgets = self._clients.get(client.client_id)
            return widgets is not None and widgets.operator

    @property
    def protected(self) -> list[Any]:
        """The inputs locked for viewers."""
        with self._lock:
            return list(self._handles.values())

    def protect_new_controls(self) -> None:
        """Lock every input of the shared panel not yet protected (and not open)."""
        if not self.access.required:
            return
        with self._lock:
            for uuid, handle in list(self.server.gui._gui_input_handle_from_uuid.items()):
                if uuid in self._open or uuid in self._handles:
                    continue
                self._handles[uuid] = handle
                self._accepted[uuid] = handle.value
                callbacks = list(handle._impl.update_cb)
                handle._impl.update_cb[:] = [self._guarded(handle, callbacks)]
                send_to_all = handle._queue_update
                object.__setattr__(handle, "_queue_update",
                                   self._disabled_kept_back(uuid, send_to_all))
                send_to_all("disabled", True)
                for widgets in self._clients.values():
                    if widgets.operator:
                        self._send_disabled(widgets.client, uuid, bool(handle.disabled))

    def _disabled_kept_back(self, uuid: str, send_to_all: Callable[[str, Any], None]
                            ) -> Callable[[str, Any], None]:
        def queue_update(name: str, value: Any) -> None:
            if name != "disabled":
                send_to_all(name, value)
                return
            with self._lock:
                for widgets in self._clients.values():
                    if widgets.operator:
                        self._send_disabled(widgets.client, uuid, bool(value))
        return queue_update

    # ---- callbacks -------------------------------------------------------------------

    def _guarded(self, handle: Any, callbacks: list[Callable[[Any], Any]]
                 ) -> Callable[[viser.GuiEvent], None]:
        uuid = self._uuid(handle)

        def dispatch(event: viser.GuiEvent) -> None:
            if getattr(self._local, "restoring", False):
                return  # our own put-back of a refused value: nothing happened
            if not self.is_operator(event.client):
                self.viser.run(self._refuse, handle, uuid, event.client)
                return
            self._accepted[uuid] = handle.value
            for callback in callbacks:
                callback(event)

        return dispatch

    def _refuse(self, handle: Any, uuid: str, client: viser.ClientHandle | None) -> None:
        log.warning("panel input %r from a locked browser (viser client %s) ignored",
                    handle.label, getattr(client, "client_id", "?"))
        if not handle._impl.is_button and handle.value != self._accepted[uuid]:
            self._local.restoring = True
            try:
                handle.value = self._accepted[uuid]
            finally:
                self._local.restoring = False
        if client is not None:
            client.add_notification("Controls locked", "Enter the operator token in the "
                                    "panel to use the controls.", auto_close_seconds=5.0)

    # ---- per-browser widgets ---------------------------------------------------------

    def _client_connected(self, client: viser.ClientHandle) -> None:
        self.viser.run(self._add_widgets, client)

    def _add_widgets(self, client: viser.ClientHandle) -> None:
        if client.client_id not in self.server.get_clients():
            return  # gone already (viser runs this callback later, on its thread pool)
        base = self._order
        orders = [None, None, None] if base is None else [base + 0.1, base + 0.2, base + 0.3]
        note = client.gui.add_markdown(VIEWER_TEXT, order=orders[0])
        field = client.gui.add_text("operator token", "", order=orders[1],
                                    hint="the operator token this console was started with")
        button = client.gui.add_button("Unlock controls", order=orders[2])
        widgets = _ClientWidgets(client, note, field, button)
        button.on_click(lambda _event: self.viser.run(self._toggle, widgets))
        with self._lock:
            self._clients[client.client_id] = widgets

    def _client_disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    def _toggle(self, widgets: _ClientWidgets) -> None:
        with self._lock:
            if widgets.operator:
                self._set_operator(widgets, False)
                widgets.note.content = VIEWER_TEXT
                return
            now = time.monotonic()
            if now < widgets.next_attempt_s:
                return
            entered = widgets.field.value
            widgets.field.value = ""  # the panel keeps no copy of the token
            wait_s = self.access.attempts.retry_after_s(PANEL_CLIENT)
            if wait_s is not None:
                widgets.note.content = TOO_MANY_TOKENS_TEXT.format(seconds=math.ceil(wait_s))
                return
            if self.access.allows_token(entered):
                self._set_operator(widgets, True)
                widgets.note.content = OPERATOR_TEXT
                log.info("operator controls unlocked in the panel (viser client %d)",
                         widgets.client.client_id)
            else:
                widgets.next_attempt_s = now + PANEL_RETRY_DELAY_S
                self.access.attempts.failed(PANEL_CLIENT)
                widgets.note.content = WRONG_TOKEN_TEXT
                log.warning("wrong operator token entered in the panel (viser client %d)",
                            widgets.client.client_id)

    def _set_operator(self, widgets: _ClientWidgets, operator: bool) -> None:
        widgets.operator = operator
        widgets.button.label = "Lock controls" if operator else "Unlock controls"
        widgets.field.visible = not operator
        for uuid, handle in self._handles.items():
            self._send_disabled(widgets.client, uuid,
                                bool(handle.disabled) if operator else True)

    @staticmethod
    def _send_disabled(client: viser.ClientHandle, uuid: str, disabled: bool) -> None:
        client._websock_connection.queue_message(
            GuiUpdateMessage(uuid, {"disabled": disabled}))
