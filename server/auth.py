"""Operator access: who may change the console, and how each way in checks it.

The console has two kinds of users. *Viewers* watch: the page, the 3D scene, the
traces, every read-only endpoint (GET) and the websocket stream are open to them, and
so is the emergency stop, which anyone who can see the console must be able to press.
The *operator* changes things: parameters, the virtual master, eye rotations, the
e-stop reset, reset, pause, recording, sessions, replay. Without an operator token
(the default, on 127.0.0.1) everyone is the operator. With one, a change needs it:

- HTTP: `require_operator_for_changes` is one dependency on the whole FastAPI app.
  Every request that is not a read (GET, HEAD, OPTIONS) and not in OPEN_TO_EVERYONE
  needs `Authorization: Bearer TOKEN`, else it gets 401 before its body is even
  validated. Being app-wide, it covers routers mounted later (sessions, replay) too.
  `TokenAttempts` counts wrong tokens per client address: after MAX_WRONG_TOKENS in
  WRONG_TOKEN_WINDOW_S, that address gets 429 with Retry-After instead of an answer.
  `document_operator_security` marks the same operations in the OpenAPI schema.
- The viser panel: `PanelAccess` shows each browser (viser client) its controls
  disabled, with a token field and an "Unlock controls" button; the right token
  enables the controls for that browser only. Server side, a locked browser's input
  never reaches the panel's callbacks, whatever it sends. The panel's wrong tokens,
  from all browsers together, count in the same `TokenAttempts` (as PANEL_CLIENT).
- Websocket messages from browsers (the stream, the viser proxy) are checked by
  `stream_message_refusal` and `viser_message_refusal`: a message that is too large,
  malformed, of a kind the console does not use or over the connection's byte budget
  closes that one connection and nobody else's.

Tokens are compared with `hmac.compare_digest` (constant time) and never logged or
shown: `OperatorToken` hides its value in repr and str.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import viser
from fastapi import APIRouter, FastAPI, HTTPException
from starlette.requests import HTTPConnection
from viser._messages import GuiUpdateMessage, Message, ViewerCameraMessage

from server.viser_loop import ViserLoop
from sessions.responses import amend_openapi, errors

log = logging.getLogger(__name__)

TOKEN_ENV = "RCM_CONSOLE_TOKEN"
MIN_TOKEN_CHARS = 8
MAX_TOKEN_CHARS = 256

# Methods that only read: open to viewers.
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# (method, route path) of the changes that anyone who can see the console may make.
OPEN_TO_EVERYONE = frozenset({("POST", "/api/estop")})

# The OpenAPI security scheme's name.
SECURITY_SCHEME = "operatorToken"

# Largest websocket message a browser may send. The stream expects none (a small one is
# ignored); viser's client sends its camera and panel values, a few hundred bytes.
MAX_STREAM_CLIENT_MESSAGE_BYTES = 4 * 1024
MAX_VISER_CLIENT_MESSAGE_BYTES = 64 * 1024
# What one browser may send the 3D scene per second (a camera being dragged sends
# about 20 KB/s).
VISER_CLIENT_BYTES_PER_S = 256 * 1024
# The only messages of viser's client the console uses (viser/_messages.py): the camera
# (viser counts a client, and takes its input, once it has sent one) and panel values.
# Everything else (file uploads, share-URL requests, scene clicks, drags, renders, ...)
# is refused.
VISER_CLIENT_MESSAGES = (ViewerCameraMessage, GuiUpdateMessage)

# Websocket close codes (RFC 6455).
CLOSE_UNSUPPORTED_DATA = 1003
CLOSE_POLICY_VIOLATION = 1008
CLOSE_MESSAGE_TOO_BIG = 1009

# Wrong tokens sent over HTTP from one client address: after MAX_WRONG_TOKENS within
# WRONG_TOKEN_WINDOW_S, every request of that address that needs the token gets 429
# (with Retry-After) until the oldest of them leaves the window.
MAX_WRONG_TOKENS = 10
WRONG_TOKEN_WINDOW_S = 60.0
# Addresses remembered at most (the oldest are forgotten first).
MAX_TRACKED_CLIENTS = 4096

# A wrong token typed into the panel: further attempts from that browser are ignored
# for this long, so the panel is no faster a way to guess than the API.
PANEL_RETRY_DELAY_S = 1.0


class TokenError(ValueError):
    """An operator token that cannot be used (too short, spaces, ...)."""


class OperatorToken:
    """The operator's secret. Its value never appears in repr, str or logs."""

    __slots__ = ("_secret",)

    def __init__(self, text: str) -> None:
        if not MIN_TOKEN_CHARS <= len(text) <= MAX_TOKEN_CHARS:
            raise TokenError(f"the operator token must be {MIN_TOKEN_CHARS} to "
                             f"{MAX_TOKEN_CHARS} characters long, got {len(text)}")
        # It travels in an HTTP header: visible ASCII only, no spaces.
        if not all("!" <= ch <= "~" for ch in text):
            raise TokenError("the operator token may use visible ASCII characters only "
                             "(no spaces)")
        self._secret = text.encode("ascii")

    def matches(self, candidate: str | None) -> bool:
        """True if candidate is the token (constant time in the candidate's content)."""
        if candidate is None:
            return False
        return hmac.compare_digest(candidate.encode("utf-8", "replace"), self._secret)

    def __repr__(self) -> str:
        return "OperatorToken(<hidden>)"

    __str__ = __repr__


def token_from_options(cli_value: str | None,
                       environ: Mapping[str, str]) -> OperatorToken | None:
    """The token from `--token`, else from RCM_CONSOLE_TOKEN; None if neither is set
    (an empty value counts as not set). Raises TokenError for an unusable token."""
    text = cli_value if cli_value else environ.get(TOKEN_ENV, "")
    return OperatorToken(text) if text else None


def is_loopback_host(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1, localhost).

    "0.0.0.0", "::" and "" listen on every interface; a host name other than localhost
    may resolve to anything: neither counts as loopback.
    """
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class TokenAttempts:
    """Wrong tokens per client address in a sliding window, to slow guessing down."""

    def __init__(self, limit: int = MAX_WRONG_TOKENS, window_s: float = WRONG_TOKEN_WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.limit = limit
        self.window_s = window_s
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[str, deque[float]] = {}

    def retry_after_s(self, client: str) -> float | None:
        """None if this client may try a token now, else how long it must wait (s)."""
        now = self._clock()
        with self._lock:
            failures = self._failures.get(client)
            if failures is None:
                return None
            while failures and now - failures[0] >= self.window_s:
                failures.popleft()
            if not failures:
                del self._failures[client]
                return None
            if len(failures) < self.limit:
                return None
            return self.window_s - (now - failures[0])

    def failed(self, client: str) -> None:
        with self._lock:
            failures = self._failures.pop(client, None) or deque(maxlen=self.limit)
            failures.append(self._clock())
            self._failures[client] = failures  # the most recent last
            while len(self._failures) > MAX_TRACKED_CLIENTS:
                del self._failures[next(iter(self._failures))]


class OperatorAccess:
    """The console's access policy: with no token, anyone may change anything; with a
    token, changes need it, and wrong tokens are counted per client (`attempts`)."""

    def __init__(self, token: OperatorToken | None = None) -> None:
        self._token = token
        self.attempts = TokenAttempts()

    @property
    def required(self) -> bool:
        return self._token is not None

    def allows_token(self, candidate: str | None) -> bool:
        return self._token is None or self._token.matches(candidate)

    def allows_header(self, authorization: str | None) -> bool:
        """Whether an `Authorization` header value carries the token (Bearer scheme)."""
        if self._token is None:
            return True
        scheme, _, credentials = (authorization or "").strip().partition(" ")
        return scheme.lower() == "bearer" and self._token.matches(credentials.strip())


OPEN_ACCESS = OperatorAccess(None)


def needs_token(method: str, route_path: str) -> bool:
    """Whether a request to this route (its path template) is a change that needs the
    operator token when one is set."""
    method = method.upper()
    return method not in SAFE_METHODS and (method, route_path) not in OPEN_TO_EVERYONE


def app_access(app: Any) -> OperatorAccess:
    """The policy installed on a FastAPI app (`app.state.operator_access`)."""
    return getattr(app.state, "operator_access", OPEN_ACCESS)


async def require_operator_for_changes(connection: HTTPConnection) -> None:
    """FastAPI dependency for the whole app: 401 for a change without the token.

    Websocket connections pass: the stream only sends, and what a browser sends to the
    3D scene is checked per browser by `PanelAccess`.
    """
    if connection.scope["type"] != "http":
        return
    route = connection.scope.get("route")
    path = getattr(route, "path", connection.url.path)
    if not needs_token(connection.scope["method"], path):
        return
    if checked_header(connection):
        return
    raise HTTPException(401, "this change needs the operator token: send the header "
                             "'Authorization: Bearer TOKEN'",
                        headers={"WWW-Authenticate": "Bearer"})


def client_address(connection: HTTPConnection) -> str:
    """What wrong tokens are counted under: the client's address, with every loopback
    address as one (any local user can send from any of 127.0.0.0/8) and an IPv6
    address by its /64 (what one host is given to choose from)."""
    host = connection.client.host if connection.client is not None else "unknown"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host
    if address.is_loopback or (isinstance(address, ipaddress.IPv6Address) and
                               address.ipv4_mapped is not None and
                               address.ipv4_mapped.is_loopback):
        return "loopback"
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is None:
        return str(ipaddress.ip_network(f"{address}/64", strict=False))
    return host


def checked_header(connection: HTTPConnection) -> bool:
    """Whether the request's Authorization header carries the token; 429 (HTTPException)
    for a token while its address has sent too many wrong ones, which a wrong one here
    counts. A request without a token is no attempt: it is answered 401 as ever."""
    access = app_access(connection.app)
    if not access.required:
        return True
    header = connection.headers.get("authorization")
    if header is None:
        return False
    client = client_address(connection)
    wait_s = access.attempts.retry_after_s(client)
    if wait_s is not None:
        raise HTTPException(429, f"too many wrong operator tokens from this address; try "
                                 f"again in {math.ceil(wait_s)} s",
                            headers={"Retry-After": str(math.ceil(wait_s))})
    if access.allows_header(header):
        return True
    access.attempts.failed(client)
    log.warning("wrong operator token from %s", client)
    return False


def document_operator_security(app: FastAPI) -> None:
    """Mark, in the app's OpenAPI schema, the operations that need the token."""
    def amend(schema: dict[str, Any]) -> None:
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes[SECURITY_SCHEME] = {
            "type": "http", "scheme": "bearer",
            "description": "The operator token (`rcm-console serve --token`, or the "
                           f"{TOKEN_ENV} environment variable). Needed for every change "
                           "when the console has one; reads and the emergency stop are "
                           "open to everyone."}
        for path, operations in schema.get("paths", {}).items():
            for method, operation in operations.items():
                if needs_token(method, path):
                    operation["security"] = [{SECURITY_SCHEME: []}]
                    responses = operation.setdefault("responses", {})
                    for code, response in errors(401, 429).items():
                        responses[str(code)] = response

    amend_openapi(app, amend)


def operator_router() -> APIRouter:
    """GET /api/operator: whether a token is required and whether the request's
    Authorization header carries it (the page uses this to show its token state)."""
    router = APIRouter(prefix="/api", tags=["console"])

    @router.get("/operator", summary="is a token required, and does this request carry it",
                responses=errors(429))
    def operator(connection: HTTPConnection) -> dict[str, bool]:
        return {"token_required": app_access(connection.app).required,
                "operator": checked_header(connection)}

    return router


# ---- websocket messages from browsers ---------------------------------------------

@dataclass(frozen=True)
class Refusal:
    """Why a websocket message is refused: the close code and reason to send."""

    code: int
    reason: str


def _size(message: Mapping[str, Any]) -> tuple[bytes | None, str | None, int]:
    data, text = message.get("bytes"), message.get("text")
    size = len(data) if data is not None else len(text.encode()) if text is not None else 0
    return data, text, size


def stream_message_refusal(message: Mapping[str, Any]) -> Refusal | None:
    """A received ASGI websocket message on /api/stream: the stream takes no input, so a
    small message is ignored and a large one refused."""
    _, _, size = _size(message)
    if size > MAX_STREAM_CLIENT_MESSAGE_BYTES:
        return Refusal(CLOSE_MESSAGE_TOO_BIG, f"the stream takes no input; message of "
                                              f"{size} bytes refused")
    return None


class ByteBudget:
    """At most bytes_per_s bytes in each second (fixed one-second windows)."""

    def __init__(self, bytes_per_s: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.bytes_per_s = bytes_per_s
        self._clock = clock
        self._window_start_s = clock()
        self._spent = 0

    def spend(self, size: int) -> bool:
        """Count size bytes; False once this second's budget is exceeded."""
        now = self._clock()
        if now - self._window_start_s >= 1.0:
            self._window_start_s, self._spent = now, 0
        self._spent += size
        return self._spent <= self.bytes_per_s


def viser_message_refusal(message: Mapping[str, Any],
                          budget: ByteBudget | None = None) -> Refusal | None:
    """A received ASGI websocket message on the viser proxy, before it goes to viser.

    viser's client sends binary msgpack messages; refused are text, anything larger
    than MAX_VISER_CLIENT_MESSAGE_BYTES or beyond the connection's `budget`, anything
    viser cannot decode, any message but VISER_CLIENT_MESSAGES, and GUI updates of
    anything but a control's value (viser would apply them to the shared panel).
    """
    data, text, size = _size(message)
    if size > MAX_VISER_CLIENT_MESSAGE_BYTES:
        return Refusal(CLOSE_MESSAGE_TOO_BIG, f"message of {size} bytes refused")
    if budget is not None and not budget.spend(size):
        return Refusal(CLOSE_POLICY_VIOLATION, f"more than {budget.bytes_per_s} bytes "
                                               f"in one second refused")
    if data is None:
        return Refusal(CLOSE_UNSUPPORTED_DATA, "the 3D scene takes binary messages only"
                       if text is not None else "empty message")
    try:
        decoded = Message.deserialize(data)
    except Exception as exc:  # untrusted bytes: whatever viser's decoder raises on them
        return Refusal(CLOSE_UNSUPPORTED_DATA, f"malformed message ({type(exc).__name__})")
    if not isinstance(decoded, VISER_CLIENT_MESSAGES):
        return Refusal(CLOSE_POLICY_VIOLATION,
                       f"the 3D scene takes no {type(decoded).__name__}")
    if isinstance(decoded, GuiUpdateMessage) and (
            not isinstance(decoded.updates, dict) or set(decoded.updates) != {"value"}):
        return Refusal(CLOSE_POLICY_VIOLATION, "a panel update may change a value only")
    return None


# ---- the viser panel --------------------------------------------------------------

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
