"""`rcm-console` as a subprocess: started, its URL read, stopped."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from server.benchmarks.page import URL_PATTERN

CONSOLE = str(Path(sys.executable).with_name("rcm-console"))


class RunningConsole:
    """A `rcm-console` subprocess and the URL it printed (output goes to files)."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.stdout_path = tmp_path / "console.stdout"
        self.stderr_path = tmp_path / "console.stderr"
        with self.stdout_path.open("w") as out, self.stderr_path.open("w") as err:
            self.process = subprocess.Popen([CONSOLE, *args], stdout=out, stderr=err)
        self.url = self._wait_for_url(60.0)

    def _wait_for_url(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            match = URL_PATTERN.search(self.stdout_path.read_text())
            if match:
                return match.group(1)
            if self.process.poll() is not None:
                break
            time.sleep(0.1)
        self.stop()
        raise AssertionError(f"no URL printed; stderr: {self.stderr_path.read_text()}")

    def get_json(self, path: str) -> dict:
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(self.url + path.lstrip("/"), timeout=10) as response:
            return json.load(response)

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C, as a user would; the exit status."""
        self.process.send_signal(signal.SIGINT)
        return self.process.wait(timeout_s)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def run_console(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CONSOLE, *args], capture_output=True, text=True, timeout=60)
