"""Requests the console takes from itself only (server/web/guard.py): a change without
the header `X-RCM-Request: 1`, from another Origin or another site gets 403; a foreign
Host 400; a websocket from another Origin is refused before it is accepted; a body over
64 KiB gets 413 at once, with or without Content-Length, while a viewer's e-stop still
applies. Against consoles served in this process, with and without a token."""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pydantic
import pytest
import websockets
import websockets.sync.client as ws_client
from support.cli import run_console
from support.console import BEARER, Served, served_console

from controller.requests import SetParams
from server.web.bodies import body_for
from server.web.guard import (
    CHANGE_HEADER,
    MAX_BODY_BYTES,
    GuardPolicy,
    HostNameError,
    allowed_host_names,
    checked_host_name,
    host_name,
    is_own_origin,
)
from server.web.viser_wire import SUBPROTOCOL

EVIL = "http://evil.example"


@pytest.fixture(scope="module", params=[None, "with-token"])
def served(request: pytest.FixtureRequest,
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    kwargs: dict[str, Any] = {"token": None} if request.param is None else {}
    with served_console(tmp_path_factory.mktemp("sessions"), **kwargs) as served:
        yield served


def operator(served: Served) -> dict[str, str]:
    return BEARER if served.console.access.required else {}


def bare_http(served: Served) -> httpx.Client:
    """A client that sends only what a cross-site page could make a browser send."""
    return httpx.Client(base_url=served.url, timeout=10, trust_env=False)


def own_origin(served: Served) -> str:
    return served.url


def snapshot(served: Served) -> dict[str, Any]:
    state = served.http.get("/api/state").json()
    return {key: state[key] for key in ("params", "estop", "paused", "master_command")}


@pytest.fixture
def latched(served: Served) -> Iterator[None]:
    """The e-stop latched and the twin paused, as the attack found them."""
    assert served.http.post("/api/estop").status_code == 200
    assert served.http.post("/api/pause", headers=operator(served)).status_code == 200
    yield
    served.http.post("/api/estop/reset", headers=operator(served))
    served.http.post("/api/resume", headers=operator(served))


# ---- the rules ---------------------------------------------------------------------

def test_own_origin_and_host_names() -> None:
    assert is_own_origin("http://127.0.0.1:8000", "127.0.0.1:8000")
    assert is_own_origin("https://Console.Lab", "console.lab")
    for origin in ("http://127.0.0.1:8001", "null", "http://evil.example", "127.0.0.1:8000",
                   "ftp://127.0.0.1:8000"):
        assert not is_own_origin(origin, "127.0.0.1:8000"), origin
    assert host_name("[::1]:8000") == "::1" and host_name("LocalHost.:80") == "localhost"
    assert host_name("console.lab") == "console.lab"
    assert allowed_host_names() == {"127.0.0.1", "localhost", "::1"}
    assert allowed_host_names("0.0.0.0", ["Console.lab", "[fe80::1]", "10.0.0.5"]) == {
        "127.0.0.1", "localhost", "::1", "console.lab", "fe80::1", "10.0.0.5"}
    for bad in ("http://console.lab", "console.lab:8000", "*.lab", "", "a b", "x/y"):
        with pytest.raises(HostNameError):
            checked_host_name(bad)


def test_serve_refuses_a_bad_allowed_host() -> None:
    result = run_console("serve", "--port", "0", "--allowed-host", "console.lab:8000")
    assert result.returncode == 2 and "--allowed-host" in result.stderr


# ---- changes from other pages ------------------------------------------------------

def test_cross_site_changes_get_403_and_change_nothing(served: Served, latched: None) -> None:
    before = snapshot(served)
    token = operator(served)
    with bare_http(served) as bare:
        attempts = [
            # A no-cors fetch or a form post: no header of the page's choosing.
            bare.post("/api/estop/reset", headers={"Origin": EVIL, **token}),
            bare.post("/api/resume", headers={"Sec-Fetch-Site": "cross-site", **token}),
            bare.post("/api/recording/start", content=b"label=x", headers={
                "Content-Type": "application/x-www-form-urlencoded", "Origin": EVIL}),
            bare.put("/api/params", json={"beta_mN": 5.0}, headers=token),
            bare.post("/api/estop/reset", headers={CHANGE_HEADER: "true", **token}),
            # The header, but from elsewhere.
            served.http.post("/api/estop/reset", headers={"Origin": EVIL, **token}),
            served.http.post("/api/resume", headers={"Origin": "null", **token}),
            served.http.post("/api/resume", headers={"Sec-Fetch-Site": "same-site",
                                                     **token}),
            served.http.delete("/api/sessions/x", headers={"Origin": EVIL, **token}),
        ]
    for response in attempts:
        assert response.status_code == 403, response.request
        assert response.json()["detail"]
    assert "X-RCM-Request: 1" in attempts[0].json()["detail"]
    assert "another origin" in attempts[5].json()["detail"]
    time.sleep(0.1)
    assert snapshot(served) == before
    assert not served.console.recording.recording


def test_the_page_s_own_changes_and_the_estop_still_work(served: Served,
                                                        latched: None) -> None:
    page = {"Origin": own_origin(served), "Sec-Fetch-Site": "same-origin"}
    with bare_http(served) as bare:
        assert bare.post("/api/estop", headers=page).status_code == 403  # no header
    assert served.http.post("/api/estop", headers=page).status_code == 200
    reset = served.http.post("/api/estop/reset", headers={**page, **operator(served)})
    assert reset.status_code == 200, reset.text
    assert served.http.post("/api/resume", headers={"Sec-Fetch-Site": "none",
                                                    **operator(served)}).status_code == 200
    state = snapshot(served)
    assert state["estop"] is False and state["paused"] is False


def test_reads_need_no_header(served: Served) -> None:
    with bare_http(served) as bare:
        for path in ("/", "/api/state", "/api/health", "/viser/", "/openapi.json"):
            assert bare.get(path, headers={"Origin": EVIL}).status_code == 200, path


# ---- DNS rebinding -----------------------------------------------------------------

def test_a_foreign_host_gets_400_and_changes_nothing(served: Served) -> None:
    before = served.http.get("/api/params").json()
    for host in ("attacker.example", "attacker.example:8000", "127.0.0.1.evil.example"):
        changed = served.http.put("/api/params", json={"beta_mN": 5.0},
                                  headers={"Host": host, **operator(served)})
        assert changed.status_code == 400, host
        assert "--allowed-host" in changed.json()["detail"]
        assert served.http.get("/api/state", headers={"Host": host}).status_code == 400
    assert served.http.get("/api/params").json() == before
    port = served.url.rsplit(":", 1)[1]
    for host in (f"localhost:{port}", f"[::1]:{port}", "127.0.0.1"):
        assert served.http.get("/api/health", headers={"Host": host}).status_code == 200


def test_allowed_hosts_are_answered(tmp_path: Path) -> None:
    with served_console(tmp_path, token=None,
                        guard=GuardPolicy(allowed_host_names("127.0.0.1",
                                                             ["console.lab"]))) as served:
        assert served.http.get("/api/health", headers={"Host": "console.lab"}
                               ).status_code == 200
        assert served.http.get("/api/health", headers={"Host": "other.lab"}
                               ).status_code == 400


# ---- websockets --------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/api/stream", "/viser"])
def test_a_websocket_from_another_origin_is_refused_before_accept(served: Served,
                                                                 path: str) -> None:
    url = served.ws_url + path
    for origin in (EVIL, "null", served.url.replace("127.0.0.1", "localhost")):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            ws_client.connect(url, origin=origin, subprotocols=[SUBPROTOCOL],
                              open_timeout=10, proxy=None)  # type: ignore[list-item]
        assert refused.value.response.status_code == 403, origin
        assert b"another origin" in refused.value.response.body
    with pytest.raises(websockets.exceptions.InvalidStatus) as foreign_host:
        ws_client.connect(url, additional_headers={"Host": "attacker.example"},
                          open_timeout=10, proxy=None)
    assert foreign_host.value.response.status_code == 400
    # The console's own page, and a client that is no browser (no Origin).
    for origin in (served.url, None):
        with ws_client.connect(url, origin=origin, subprotocols=[SUBPROTOCOL],  # type: ignore
                               open_timeout=10, proxy=None, max_size=None) as socket_:
            assert socket_.recv(timeout=10)


# ---- bodies ------------------------------------------------------------------------

def raw_request(served: Served, head: str, body_chunks: Iterator[bytes]
                ) -> tuple[int, float]:
    """Send one request on a raw socket (the body from another thread, so that an
    early answer is seen at once); the status and the seconds until it came."""
    host, port = served.url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)

    def send_body() -> None:
        try:
            for chunk in body_chunks:
                sock.sendall(chunk)
        except OSError:
            pass  # the server answered and closed: what the test wants

    started = time.monotonic()
    sock.sendall(head.encode())
    sender = threading.Thread(target=send_body, daemon=True)
    sender.start()
    answer = b""
    while b"\r\n" not in answer:
        data = sock.recv(4096)
        if not data:
            break
        answer += data
    elapsed = time.monotonic() - started
    sock.close()
    sender.join(10)
    return int(answer.split()[1]), elapsed


def head(served: Served, extra: str) -> str:
    token = BEARER["Authorization"] if served.console.access.required else "none"
    return (f"PUT /api/params HTTP/1.1\r\nHost: {served.url.removeprefix('http://')}\r\n"
            f"{CHANGE_HEADER}: 1\r\nAuthorization: {token}\r\n"
            f"Content-Type: application/json\r\n{extra}\r\n")


def ten_megabytes(chunked: bool) -> Iterator[bytes]:
    piece = b"[" + b"1," * (64 * 1024) + b"1]"
    for _ in range(10 * 1024 * 1024 // len(piece)):
        yield (f"{len(piece):x}\r\n".encode() + piece + b"\r\n") if chunked else piece


def estop_round_trip_s(viewer: httpx.Client) -> float:
    """A viewer's e-stop: the seconds until the loop has applied it (the answer)."""
    started = time.monotonic()
    response = viewer.post("/api/estop", headers={CHANGE_HEADER: "1"})
    assert response.status_code == 200
    return time.monotonic() - started


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_10_mb_body_gets_413_at_once_and_the_estop_still_applies(
        served: Served, chunked: bool) -> None:
    """Bounds: 100 ms for the 413 and 50 ms for the e-stop, or on a machine so busy
    that an e-stop alone takes longer, twice what it takes there without the body; the
    best of three attempts (the defect took seconds every time)."""
    before = served.http.get("/api/params").json()
    extra = "Transfer-Encoding: chunked\r\n" if chunked else \
        f"Content-Length: {10 * 1024 * 1024}\r\n"
    attempts = []
    with bare_http(served) as viewer:
        for _ in range(3):
            idle_s = sorted(estop_round_trip_s(viewer) for _ in range(3))[1]
            served.http.post("/api/estop/reset", headers=operator(served))
            estop_s: list[float] = []
            # The viewer presses the e-stop while the large body arrives.
            pressing = threading.Timer(0.005, lambda seen=estop_s: seen.append(
                estop_round_trip_s(viewer)))
            pressing.start()
            try:
                status, answer_s = raw_request(served, head(served, extra),
                                               ten_megabytes(chunked))
                pressing.join(10)
            finally:
                served.http.post("/api/estop/reset", headers=operator(served))
            assert status == 413 and estop_s
            attempts.append((round(answer_s * 1000), round(estop_s[0] * 1000),
                             round(idle_s * 1000)))
            if answer_s < max(0.1, 2 * idle_s) and estop_s[0] < max(0.05, 2 * idle_s):
                break
        else:
            raise AssertionError(f"(413 ms, e-stop ms, idle e-stop ms): {attempts}")
    assert served.http.get("/api/params").json() == before


def test_a_second_host_or_origin_header_is_refused(served: Served) -> None:
    """uvicorn's httptools parser passes duplicate headers on (h11 refused them): the
    guard refuses a second Host or Origin itself, whatever the first one says."""
    host = served.url.removeprefix("http://")
    for extra, status in ((f"Host: {host}\r\nHost: attacker.example\r\n", 400),
                          (f"Host: {host}\r\nOrigin: {served.url}\r\nOrigin: {EVIL}\r\n",
                           403)):
        request = (f"POST /api/estop HTTP/1.1\r\n{extra}{CHANGE_HEADER}: 1\r\n"
                   "Content-Length: 0\r\nConnection: close\r\n\r\n").encode()
        with socket.create_connection(("127.0.0.1", int(host.split(":")[1])), 10) as sock:
            sock.sendall(request)
            answer = b""
            while chunk := sock.recv(65536):
                answer += chunk
        assert int(answer.split(b" ")[1]) == status, (extra, answer[:200])
    assert not served.http.get("/api/state").json()["estop"]


def test_bodies_of_one_byte_chunks_do_not_hold_the_estop_up(served: Served) -> None:
    """The attack: four clients each sending 60000 chunks of one byte (360 KB) held the
    event loop, and a viewer's e-stop, for up to 7 s (h11 parses each chunk in Python).
    Bound: 1 s, or on a machine so busy that an e-stop alone takes longer, 5 times that."""
    with bare_http(served) as viewer:
        idle_s = sorted(estop_round_trip_s(viewer) for _ in range(3))[1]
        body = b"".join(b"1\r\n \r\n" for _ in range(60000)) + b"0\r\n\r\n"
        attackers = [threading.Thread(target=raw_request, args=(
            served, head(served, "Transfer-Encoding: chunked\r\n"), iter([body])))
            for _ in range(4)]
        for attacker in attackers:
            attacker.start()
        try:
            time.sleep(0.05)
            during_s = max(estop_round_trip_s(viewer) for _ in range(5))
        finally:
            for attacker in attackers:
                attacker.join(30)
            served.http.post("/api/estop/reset", headers=operator(served))
    assert during_s < max(1.0, 5 * idle_s), (during_s, idle_s)


@pytest.mark.parametrize("chunked", [False, True], ids=["length", "chunked"])
def test_a_body_just_over_the_limit_is_read_to_its_end_before_the_413(
        served: Served, chunked: bool) -> None:
    """CI saw "connection reset by peer" in place of the 413: the server answered from
    the headers and closed while the body was still arriving, and the kernel resets
    such a connection. Now the refused body is read (and dropped) first: no answer
    while the body is still to come, then the 413 and a clean close."""
    body = b" " * (MAX_BODY_BYTES + 1)
    if chunked:
        extra = "Transfer-Encoding: chunked\r\n"
        first, rest = f"{len(body):x}\r\n".encode() + body + b"\r\n", b"0\r\n\r\n"
    else:
        extra = f"Content-Length: {len(body)}\r\n"
        first, rest = body[:MAX_BODY_BYTES // 2], body[MAX_BODY_BYTES // 2:]
    host, port = served.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(head(served, extra).encode() + first)
        readable, _, _ = select.select([sock], [], [], 0.2)
        assert not readable, sock.recv(200)
        sock.sendall(rest)
        answer = b""
        while chunk := sock.recv(65536):  # a reset raises here
            answer += chunk
    assert answer.startswith(b"HTTP/1.1 413 "), answer[:200]


def test_a_body_at_the_limit_is_read_and_one_byte_more_is_not(served: Served) -> None:
    padding = " " * (MAX_BODY_BYTES - len('{"beta_mN": 80}'))
    at_limit = f'{{"beta_mN": 80}}{padding}'.encode()
    assert len(at_limit) == MAX_BODY_BYTES
    headers = {"Content-Type": "application/json", **operator(served)}
    before = served.http.get("/api/params").json()["beta_mN"]
    try:
        assert served.http.put("/api/params", content=at_limit,
                               headers=headers).status_code == 200
        assert served.http.put("/api/params", content=at_limit + b" ",
                               headers=headers).status_code == 413
        # Chunked (no Content-Length), one byte over.
        assert served.http.put("/api/params", content=iter([at_limit, b" "]),
                               headers=headers).status_code == 413
    finally:
        served.http.put("/api/params", json={"beta_mN": before}, headers=headers)


def test_a_422_does_not_echo_the_input(served: Served) -> None:
    secret = "do-not-echo-" + "x" * 1000
    for body in ({"beta_mN": secret}, {secret: 1.0}, {"beta_mN": [secret] * 50}):
        response = served.http.put("/api/params", json=body, headers=operator(served))
        assert response.status_code == 422
        assert secret not in response.text and "do-not-echo-" + "x" * 100 not in response.text
        assert len(response.text) < 4000
        assert all(set(error) == {"loc", "msg", "type"} for error in response.json()["detail"])


def test_validating_the_largest_body_is_quick(served: Served) -> None:
    """Many unknown keys up to the limit, the costliest body to validate (in the event
    loop): refused in about a millisecond, not after one error record per key."""
    params_body = body_for(SetParams)
    assert params_body is not None
    keys = {f"k{i}": i for i in range(5000)}
    body = httpx.Request("PUT", "/", json=keys).content
    assert len(body) <= MAX_BODY_BYTES
    parsed = json.loads(body)
    validated_s = []
    for _ in range(5):
        started = time.perf_counter()
        with pytest.raises(pydantic.ValidationError) as refused:
            params_body.model_validate(parsed)
        validated_s.append(time.perf_counter() - started)
    assert "at most" in str(refused.value)
    assert min(validated_s) < 0.005, validated_s
    response = served.http.put("/api/params", content=body, headers={
        "Content-Type": "application/json", **operator(served)})
    assert response.status_code == 422 and len(response.text) < 1000
