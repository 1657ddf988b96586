"""The replay timeline: twin time up to the first reset, then the runs end to end."""

from __future__ import annotations

import numpy as np

from sessions.timeline import Timeline


def test_the_runs_between_resets_are_laid_end_to_end_in_twin_time() -> None:
    # Twin time 5.0..5.4, reset to 0, 0.0..0.2, reset again, 0.0..0.1.
    t_s = np.array([5.0, 5.1, 5.2, 5.3, 5.4, 0.0, 0.1, 0.2, 0.0, 0.1])
    timeline = Timeline(t_s, np.nonzero(np.diff(t_s) < 0)[0])
    assert np.allclose(timeline.position_s, [5.0, 5.1, 5.2, 5.3, 5.4, 5.4, 5.5, 5.6, 5.6,
                                             5.7])
    assert (timeline.start_s, timeline.end_s) == (5.0, float(timeline.position_s[-1]))
    assert [timeline.run(i) for i in (0, 4, 5, 7, 8, 9)] == [1, 1, 2, 2, 3, 3]
    assert timeline.runs() == [{"timeline_s": 5.0, "t_s": 5.0},
                               {"timeline_s": 5.4, "t_s": 0.0},
                               {"timeline_s": float(timeline.position_s[8]), "t_s": 0.0}]
    # A place is the last sample at or before it: a run's start is its first sample.
    assert [timeline.index_at(x) for x in (0.0, 5.0, 5.25, 5.4, 5.55, 5.65, 99.0)] == \
        [0, 0, 2, 5, 6, 8, 9]


def test_without_a_reset_the_timeline_is_twin_time() -> None:
    t_s = np.array([0.0, 0.01, 0.02, 0.03])
    timeline = Timeline(t_s, np.array([], dtype=int))
    assert timeline.position_s.tolist() == t_s.tolist()
    assert timeline.runs() == [{"timeline_s": 0.0, "t_s": 0.0}]
    assert timeline.index_at(0.025) == 2
