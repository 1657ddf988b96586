"""A page of another origin, opened in headless Chromium beside the default console
(loopback, no token), tries what the reported attack did: no-cors fetch POSTs that
release the e-stop and resume the twin, a form post that starts a recording, a fetch
with the console's header (which needs a preflight the console never grants) and
websockets to the stream and the 3D scene. The console's state is unchanged."""

from __future__ import annotations

import contextlib
import http.server
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.browser import BROWSER_TESTS, CHROMIUM, CHROMIUM_ARGS, playwright_sync
from support.console import Served, served_console

pytestmark = BROWSER_TESTS

# The attacker's page: every attempt reports what the browser let it see.
EVIL_PAGE = """<!doctype html><html><body>
<form id="form" method="POST" action="{console}api/recording/start" target="sink">
  <input name="label" value="evil"></form>
<iframe name="sink"></iframe>
<script>
const console_ = "{console}";
const results = {{}};
window.results = results;
async function attempt(name, run) {{
  try {{ results[name] = await run(); }} catch (error) {{ results[name] = "error: " + error; }}
}}
function socket(path) {{
  return new Promise((resolve) => {{
    const ws = new WebSocket(console_.replace("http", "ws") + path);
    ws.onopen = () => {{ resolve("open"); ws.close(); }};
    ws.onerror = () => resolve("refused");
  }});
}}
window.attack = async () => {{
  for (const path of ["api/estop/reset", "api/resume", "api/reset-learning",
                      "api/recording/start", "api/master/preset"]) {{
    await attempt(path, () => fetch(console_ + path, {{method: "POST", mode: "no-cors"}})
      .then((r) => r.type));
  }}
  await attempt("with-header", () => fetch(console_ + "api/resume", {{
    method: "POST", headers: {{"X-RCM-Request": "1"}}}}).then((r) => r.status));
  await attempt("stream", () => socket("api/stream"));
  await attempt("viser", () => socket("viser"));
  document.getElementById("form").submit();
  results.done = true;
}};
</script></body></html>"""


@contextlib.contextmanager
def evil_site(console_url: str) -> Iterator[str]:
    """A tiny http.server on another 127.0.0.1 port serving EVIL_PAGE."""
    page = EVIL_PAGE.format(console=console_url.rstrip("/") + "/").encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *args: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    with served_console(tmp_path / "sessions", token=None) as served:
        yield served


def state(served: Served) -> dict[str, Any]:
    value = served.http.get("/api/state").json()
    return {key: value[key] for key in ("estop", "paused", "params", "preset",
                                        "master_command")}


def test_a_page_of_another_origin_cannot_drive_the_console(served: Served) -> None:
    assert served.http.post("/api/estop").status_code == 200
    assert served.http.post("/api/pause").status_code == 200
    before = state(served)
    with evil_site(served.url) as evil, playwright_sync.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(evil)
            page.evaluate("window.attack()")
            page.wait_for_function("window.results.done === true", timeout=30000)
            results = page.evaluate("window.results")
            time.sleep(1.0)  # the form's post, and anything queued, would have applied
        finally:
            browser.close()
    print(json.dumps(results))
    # no-cors answers are opaque to the page; what counts is that nothing happened.
    assert results["with-header"].startswith("error")  # the preflight failed
    assert results["stream"] == "refused" and results["viser"] == "refused"
    assert state(served) == before
    assert before["estop"] is True and before["paused"] is True
    assert not served.console.recording.recording
    assert served.http.get("/api/sessions").json()["sessions"] == []
