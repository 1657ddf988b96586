"""server.web.twin_view: the RCM point's path follows the rcm-shift module's moves and
stays a point in the paper's mode."""

from __future__ import annotations

import numpy as np
from support.scene import twin_view

from controller.scenario import load_scenario
from controller.simulation import run_scenario


def shown_path(mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The path's segments after a run drawn in chunks, and the last RCM point."""
    scenario = load_scenario("phantom-master-slave", [
        f'controller.human_caused_mode="{mode}"', "events.0.axis=[0.0, 1.0, 0.0]"])
    samples = run_scenario(scenario)
    with twin_view() as view:
        for start in range(0, len(samples), 7):
            view.show_live(samples[start:start + 7], 100.0, 100.0)
        return np.asarray(view.rcm_path.points), samples[-1].rcm_point_mm


def test_the_rcm_point_s_path_shows_where_rcm_shift_moved_it() -> None:
    path, last = shown_path("rcm-shift")
    assert len(path) >= 3
    np.testing.assert_allclose(path[-1, 1], last, atol=1e-4)
    # Consecutive segments join up.
    np.testing.assert_allclose(path[1:, 0], path[:-1, 1])
    assert float(np.linalg.norm(path[-1, 1] - path[0, 0])) > 0.5  # it went somewhere


def test_in_the_paper_s_mode_the_path_is_the_rcm_point_itself() -> None:
    path, last = shown_path("paper")
    assert path.shape == (1, 2, 3)
    np.testing.assert_allclose(path[0, 0], last, atol=1e-4)
    np.testing.assert_allclose(path[0, 1], last, atol=1e-4)
