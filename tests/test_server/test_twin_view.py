"""server.web.twin_view: the RCM point's path follows the rcm-shift module's moves and
stays a point in the paper's mode; the labels and the trail wait for their period."""

from __future__ import annotations

import numpy as np
import pytest
from support.scene import twin_view

import server.web.twin_view as twin_view_module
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
        view.settle()  # the path may wait for DECOR_PERIOD_S; settled, it is current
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


def test_the_labels_and_the_trail_wait_for_the_decor_period_and_settle_draws_them(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(twin_view_module, "DECOR_PERIOD_S", 60.0)  # however slow we run
    scenario = load_scenario("phantom-master-slave")
    samples = run_scenario(scenario)
    with twin_view() as view:
        view.show_live(samples[:10], 100.0, 100.0)
        drawn = np.asarray(view.trail.points).copy()
        view.show_live(samples[10:20], 100.0, 100.0)
        np.testing.assert_array_equal(view.trail.points, drawn)
        np.testing.assert_allclose(view.rcm_marker.position, samples[19].rcm_point_mm,
                                   atol=1e-4)  # the markers move at once
        view.settle()
        assert len(view.trail.points) == 19  # 20 places, 19 segments
