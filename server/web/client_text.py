"""A panel text field that each browser has its own of: what one operator types (a
recording's label) is never sent to another browser, where the shared panel's fields
are the same for all (viser shares server-scoped GUI state between clients)."""

from __future__ import annotations

import threading
from typing import Any

import viser

from server.web.viser_loop import ViserLoop


class ClientText:
    """A text input in `folder` (a shared folder of the panel) at `order`, one per
    browser (viser client-scoped), added when the browser connects."""

    def __init__(self, server: viser.ViserServer, viser_loop: ViserLoop, folder: Any,
                 label: str, order: float, hint: str | None = None) -> None:
        self.server = server
        self.viser = viser_loop
        self.folder = folder
        self.label = label
        self.order = order
        self.hint = hint
        self._lock = threading.Lock()
        self._fields: dict[int, Any] = {}
        server.on_client_connect(lambda client: self.viser.run(self._add, client))
        server.on_client_disconnect(self._forget)

    def _add(self, client: viser.ClientHandle) -> None:
        """On viser's loop: this browser's field (none if it has gone meanwhile)."""
        if client.client_id not in self.server.get_clients():
            return
        with self.folder:
            field = client.gui.add_text(self.label, "", order=self.order, hint=self.hint)
        with self._lock:
            self._fields[client.client_id] = field

    def _forget(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._fields.pop(client.client_id, None)

    def value(self, client: viser.ClientHandle | None) -> str:
        """What `client` typed ("" for the server, or a browser without a field)."""
        if client is None:
            return ""
        with self._lock:
            field = self._fields.get(client.client_id)
        return "" if field is None else str(field.value)
