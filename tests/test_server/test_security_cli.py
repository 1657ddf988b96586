"""`rcm-console serve` and the operator token, as a user runs it: another address than
loopback needs a token, a bad token is refused with one clear line, and with a token a
change needs it. The run on 0.0.0.0 happens in a private network namespace of its own
(only its loopback exists there), so nothing listens on this machine's interfaces."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import websockets
import websockets.sync.client as ws_client
from support.cli import CONSOLE, RunningConsole, run_console
from support.console import TOKEN

from server.web.browser_messages import MAX_VISER_CLIENT_MESSAGE_BYTES
from server.web.close_codes import CLOSE_MESSAGE_TOO_BIG
from server.web.guard import CHANGE_HEADERS

# Each test starts `rcm-console` processes of its own: seconds apiece.
pytestmark = pytest.mark.slow


def without_token() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "RCM_CONSOLE_TOKEN"}


def serve(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CONSOLE, "serve", "--port", "0", *args], capture_output=True,
                          text=True, timeout=60, env=env)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.10"])
def test_any_other_address_than_loopback_needs_a_token(host: str) -> None:
    result = serve("--host", host, env=without_token())
    assert result.returncode == 2
    assert result.stdout == ""
    line, = result.stderr.strip().splitlines()
    assert f"refusing to listen on {host} without an operator token" in line
    assert "RCM_CONSOLE_TOKEN" in line and "--token" in line


@pytest.mark.parametrize(("token", "words"), [
    ("short", "8 to 256 characters"), ("with a space in it", "no spaces")])
def test_an_unusable_token_is_refused(token: str, words: str) -> None:
    for args, env in ((["--token", token], without_token()),
                      ([], {**without_token(), "RCM_CONSOLE_TOKEN": token})):
        result = serve(*args, env=env)
        assert result.returncode == 2 and words in result.stderr, (args, result.stderr)
        assert token not in result.stderr


def test_an_empty_token_counts_as_none() -> None:
    result = serve("--host", "0.0.0.0", env={**without_token(), "RCM_CONSOLE_TOKEN": ""})
    assert result.returncode == 2 and "without an operator token" in result.stderr


def test_help_explains_the_token() -> None:
    result = run_console("serve", "--help")
    assert result.returncode == 0
    assert "--token" in result.stdout and "RCM_CONSOLE_TOKEN" in result.stdout


def put_params(url: str, token: str | None) -> int:
    headers = {"Content-Type": "application/json", **CHANGE_HEADERS}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(url + "api/params", data=b'{"beta_mN": 55}',
                                     method="PUT", headers=headers)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code


def test_with_a_token_on_loopback_a_change_needs_it(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RCM_CONSOLE_TOKEN", TOKEN)
    console = RunningConsole(tmp_path, "serve", "--port", "0", "--sessions-dir",
                             str(tmp_path / "sessions"))
    try:
        assert put_params(console.url, None) == 401
        assert put_params(console.url, "wrong-token-123") == 401
        assert put_params(console.url, TOKEN) == 200
        assert console.get_json("/api/params")["beta_mN"] == 55
    finally:
        assert console.interrupt() == 0
    out = console.stdout_path.read_text()
    assert "changes need the operator token" in out
    assert TOKEN not in out + console.stderr_path.read_text()


def test_served_websockets_refuse_large_messages(tmp_path: Path) -> None:
    console = RunningConsole(tmp_path, "serve", "--port", "0", "--sessions-dir",
                             str(tmp_path / "sessions"))
    url = console.url.replace("http://", "ws://") + "api/stream"
    try:
        with ws_client.connect(url, proxy=None, max_size=None) as bystander, \
                ws_client.connect(url, proxy=None, max_size=None) as flooding:
            # Past the protocol layer's limit: refused before it is all buffered.
            flooding.send(b"\0" * (MAX_VISER_CLIENT_MESSAGE_BYTES + 1))
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                while True:
                    flooding.recv(timeout=10)
            assert closed.value.rcvd is not None
            assert closed.value.rcvd.code == CLOSE_MESSAGE_TOO_BIG
            first = json.loads(bystander.recv(timeout=10))["step"]
            for _ in range(5):
                last = json.loads(bystander.recv(timeout=10))["step"]
            assert last > first
    finally:
        assert console.interrupt() == 0


# Run inside the namespace: serve on 0.0.0.0 with the token, try a change without and
# with it, stop with Ctrl-C, print what happened as JSON.
NAMESPACE_SCRIPT = textwrap.dedent("""
    import json, re, signal, subprocess, sys, time, urllib.error, urllib.request
    console, token, out_path, err_path = sys.argv[1:5]
    with open(out_path, "w") as out, open(err_path, "w") as err:
        server = subprocess.Popen([console, "serve", "--host", "0.0.0.0", "--port", "0",
                                   "--sessions-dir", out_path + ".sessions"],
                                  stdout=out, stderr=err)
    url = None
    for _ in range(600):
        match = re.search(r"open (http://127\\.0\\.0\\.1:\\d+/)", open(out_path).read())
        if match or server.poll() is not None:
            url = match and match.group(1)
            break
        time.sleep(0.1)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    def put(authorization):
        headers = {"Content-Type": "application/json", "X-RCM-Request": "1"}
        if authorization:
            headers["Authorization"] = authorization
        request = urllib.request.Request(url + "api/params", data=b'{"beta_mN": 66}',
                                         method="PUT", headers=headers)
        try:
            with opener.open(request, timeout=10) as response:
                return response.status
        except urllib.error.HTTPError as exc:
            return exc.code
    result = {"url": url}
    if url:
        result["without"] = put(None)
        result["with"] = put("Bearer " + token)
        server.send_signal(signal.SIGINT)
    result["exit"] = server.wait(30)
    print(json.dumps(result))
""")


def test_on_every_interface_with_a_token_a_change_needs_it(tmp_path: Path) -> None:
    unshare = shutil.which("unshare")
    if unshare is None or shutil.which("ip") is None \
            or subprocess.run([unshare, "-rn", "true"]).returncode != 0:
        pytest.skip("no private network namespace here (util-linux unshare, iproute2 ip)")
    script = tmp_path / "in_namespace.py"
    script.write_text(NAMESPACE_SCRIPT)
    out, err = tmp_path / "serve.stdout", tmp_path / "serve.stderr"
    result = subprocess.run(
        [unshare, "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", sys.executable,
         str(script), CONSOLE, TOKEN, str(out), str(err)],
        capture_output=True, text=True, timeout=120,
        env={**without_token(), "RCM_CONSOLE_TOKEN": TOKEN})
    assert result.returncode == 0, result.stderr
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome["url"], err.read_text()
    assert outcome == {**outcome, "without": 401, "with": 200, "exit": 0}
    assert TOKEN not in out.read_text() + err.read_text()
