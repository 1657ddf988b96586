"""Fixtures the test folders share: `rcm-console serve` as a user starts it, the
console's page on it, a console with the operator token served in this process, and one
headless Chromium per module. A module that needs another console or page defines its
own `console`, `page` or `served`."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from support.browser import CHROMIUM, CHROMIUM_ARGS, console_page, playwright_sync
from support.cli import RunningConsole
from support.console import Served, served_console

from controller import kernels


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the adaptive step's kernels (or load them from numba's cache) before any
    test: on a fresh machine the first compilation takes ~9 s, which would otherwise fall
    within a test's timeout, a subprocess console's start for one."""
    kernels.prepare()


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningConsole]:
    """`rcm-console serve` on a free port, its sessions in a folder of the test's."""
    folder = tmp_path_factory.mktemp("console")
    running = RunningConsole(folder, "serve", "--port", "0",
                             "--sessions-dir", str(folder / "sessions"))
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture(scope="module")
def page(console: RunningConsole) -> Iterator[Any]:
    """The console's page in headless Chromium, once its panel shows beta."""
    with console_page(console.url, lambda panel: panel.get_by_text("beta (mN)")) as page:
        yield page


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """The console (phantom-master-slave, 10 ms) with `support.console.TOKEN`."""
    with served_console(tmp_path_factory.mktemp("sessions")) as served:
        yield served


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, for the module's pages."""
    with playwright_sync.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()
