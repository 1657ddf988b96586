"""The 3D view as an operator reads it, in headless Chromium: the panel's *Trocar
close-up* brings the camera to the trocar, where the markers are large, and the labels
are drawn; *Whole view* goes back. Also makes the README's close-up screenshot: in the
test's temporary folder, and in $RCM_SCREENSHOTS_DIR (docs/figures) when that is set."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from support.browser import BROWSER_TESTS, api, console_page, scene_frame, wait_for
from support.console import Served, served_console

from controller.requests import Pause, Resume
from sessions.scene import COLOUR_RCM

pytestmark = BROWSER_TESTS

SCREENSHOT = "console-trocar-close-up.png"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """The console in this process, without a token (the test reaches into its scene)."""
    with served_console(tmp_path_factory.mktemp("sessions"), token=None) as served:
        yield served


@pytest.fixture(scope="module")
def page(served: Served) -> Iterator[Any]:
    with console_page(served.url + "/", lambda panel: panel.get_by_text("beta (mN)")) as page:
        yield page


def scene_pixels(page: Any) -> np.ndarray:
    """The 3D view as the operator sees it (RGB), the panel left out."""
    shot = page.locator("#scene").screenshot()
    image = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(int)
    return image[:, : int(image.shape[1] * 0.7)]


def rcm_marker_pixels(image: np.ndarray) -> int:
    """How many pixels show the RCM point in use (its orange, shaded or lit)."""
    r, g, b = (image[..., k] for k in range(3))
    hue = (r > 170) & (g > 60) & (g < 190) & (b < 90) & (r - g > 50)
    red, green, _ = COLOUR_RCM
    assert red - green > 50  # the test looks for the scene's own orange
    return int(hue.sum())


def view(page: Any, name: str) -> None:
    scene_frame(page).get_by_role("button", name=name).click()
    time.sleep(1.5)  # the camera moves at once; one frame of software WebGL to draw it


def test_the_trocar_close_up_shows_the_markers_large(page: Any) -> None:
    view(page, "Whole view")
    whole = rcm_marker_pixels(scene_pixels(page))
    view(page, "Trocar close-up")
    close = rcm_marker_pixels(scene_pixels(page))
    # The marker, a few pixels across in the whole view, is some 30 px across here (the
    # tool's shaft, through it, hides part of it).
    assert close > 10 * max(whole, 5), (whole, close)
    view(page, "Whole view")
    assert rcm_marker_pixels(scene_pixels(page)) < close / 5


def test_the_labels_are_drawn_in_the_close_up(served: Served, page: Any) -> None:
    scene = served.console.scene
    assert scene is not None
    view(page, "Trocar close-up")
    labels = scene.view.labels
    assert {"rcm_point", "trocar_centre", "force", "force_scale"} <= set(labels)
    served.console.loop.request(Pause(source="test")).result(5)
    try:
        time.sleep(1.0)  # the last samples drawn: nothing moves now
        with_labels = scene_pixels(page)
        shown = [handle for handle in labels.values() if handle.visible]
        scene.viser.run(lambda: [setattr(h, "visible", False) for h in shown])
        time.sleep(1.5)
        without = scene_pixels(page)
        scene.viser.run(lambda: [setattr(h, "visible", True) for h in shown])
    finally:
        served.console.loop.request(Resume(source="test")).result(5)
    # The text (dark on a light box) is where the two pictures differ.
    changed = np.abs(with_labels - without).sum(axis=2) > 60
    assert changed.sum() > 2000, changed.sum()


def test_screenshot_of_the_trocar_close_up(served: Served, page: Any,
                                           tmp_path: Path) -> None:
    """The README's picture: the eye turning, the force above beta, every label."""
    url = served.url + "/"
    scene = served.console.scene
    assert scene is not None
    api(url, "/api/reset", method="POST")
    api(url, "/api/params", {"strategy": "adaptive"}, method="PUT")
    wait_for(lambda: api(url, "/api/state")["t_s"] > 1.0, 10, "the twin to run")
    api(url, "/api/eye-rotation", {"angle_rad": 0.12, "axis": [0, 1, 0],
                                          "duration_s": 2.0}, method="POST")
    wait_for(lambda: (s := api(url, "/api/state"))["force_mN"]["norm"]
             > s["params"]["beta_mN"] * 1.5, 15, "the force to rise above beta")
    view(page, "Trocar close-up")
    # Best with the effective pivot in the picture (drawn while the axis turns near it).
    with contextlib.suppress(AssertionError):
        wait_for(lambda: scene.view.pivot_marker.visible, 5, "the pivot")
    shot = tmp_path / SCREENSHOT
    page.locator("#scene").screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    folder = os.environ.get("RCM_SCREENSHOTS_DIR")
    if folder:
        shutil.copy(shot, Path(folder) / SCREENSHOT)
    print(f"\nscreenshot: {shot}")
