"""The pieces of `rcm-console reproduce` on their own: the trend check, the eye-rotation
window, the per-step bands and the progress bar."""

from __future__ import annotations

import io

import numpy as np
import pytest

from controller.scenario import load_scenario
from server.cli.batch import ProgressBar
from server.reproduce.claims import monotone_within_spread
from server.reproduce.experiments import FIG4_SCENARIO, band, rotation_window


def test_strictly_falling_points_hold() -> None:
    holds, margin, _ = monotone_within_spread([(300, 290, 310), (200, 190, 210),
                                               (100, 95, 105)])
    assert holds and margin == pytest.approx(200.0)


def test_a_rise_inside_the_repeat_spread_is_tolerated() -> None:
    # 205 > 200, but its lowest repeat (185) is below the previous highest (210).
    holds, margin, index = monotone_within_spread([(300, 290, 310), (200, 190, 210),
                                                   (205, 185, 225), (100, 95, 105)])
    assert holds
    assert (margin, index) == (pytest.approx(25.0), 2)


def test_a_rise_beyond_the_repeat_spread_fails_and_says_by_how_much() -> None:
    holds, margin, index = monotone_within_spread([(300, 290, 310), (200, 195, 205),
                                                   (250, 240, 260), (100, 95, 105)])
    assert not holds
    assert (margin, index) == (pytest.approx(-35.0), 2)


def test_a_flat_line_does_not_fall() -> None:
    holds, margin, index = monotone_within_spread([(100, 90, 110), (100, 90, 110)])
    assert not holds
    assert (margin, index) == (0.0, 0)


def test_rotation_window_matches_what_the_samples_see() -> None:
    scenario = load_scenario(FIG4_SCENARIO)
    event = scenario.events[0]
    first, end = rotation_window(scenario)

    def turned(index: int) -> float:
        angle = np.linalg.norm(event.rotvec_at(index * scenario.step_s))
        return float(angle / abs(event.angle_rad))

    assert turned(first - 1) == pytest.approx(0.0)
    assert turned(first) > 0.0
    assert turned(end - 1) == pytest.approx(1.0)
    assert turned(end - 2) < 1.0


def test_rotation_window_needs_an_eye_rotation() -> None:
    sweep = load_scenario("phantom-sweep")  # no events
    with pytest.raises(ValueError, match="no eye rotation"):
        rotation_window(sweep)


def test_band_uses_the_repeats_that_reached_each_step() -> None:
    stats = band([np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0])])
    assert stats["mean"] == [2.0, 3.0, 3.0]
    assert stats["min"] == [1.0, 2.0, 3.0]
    assert stats["max"] == [3.0, 4.0, 3.0]


def test_progress_bar_on_a_log_prints_about_ten_lines() -> None:
    stream = io.StringIO()
    bar = ProgressBar(stream)
    for done in range(1, 271):
        bar(done, 270)
    lines = stream.getvalue().splitlines()
    assert 10 <= len(lines) <= 11
    assert lines[-1].startswith("reproduce [" + "#" * 30 + "] 270/270 runs")
