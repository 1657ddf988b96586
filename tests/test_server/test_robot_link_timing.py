"""The robot's timing of the link: each STATE to the first command that acks it (late,
unanswered, gaps counted), and, through the fake robot and the console's loop stepped
by hand, a delay injected in the robot's sends shows up in full in the latency."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.robot import PERIOD_S, Rig

from server.robot.link_timing import LinkTiming


def test_late_unanswered_and_missing_packets_are_counted() -> None:
    timing = LinkTiming()
    timing.state_sent(1, 0.0)  # before start: not measured
    timing.start()
    for sequence in (2, 3, 4, 5):
        timing.state_sent(sequence, sequence * 1e-3)
    timing.received(10, 2, 2.2e-3)  # state 2 answered in 0.2 ms
    timing.received(11, 2, 2.9e-3)  # a second answer to it does not count
    timing.received(13, 3, 4.5e-3)  # console packet 12 missing; state 3: 1.5 ms, late
    timing.received(14, None, 4.6e-3)  # a heartbeat
    timing.received(15, 5, 5.4e-3)  # state 4 never answered
    timing.stop()
    timing.state_sent(6, 6e-3)  # after stop: not measured
    summary = timing.summary(1e-3)
    assert (summary.states, summary.answered, summary.late, summary.unanswered,
            summary.sequence_gaps) == (4, 3, 1, 1, 1)
    assert summary.latency_us_max == pytest.approx(1500.0)
    assert summary.latency_us_p50 == pytest.approx(400.0)
    assert summary.missed_fraction == pytest.approx(0.5)


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_a_delay_of_the_robots_states_shows_in_the_measured_latency(
        tmp_path: Path, transport: str) -> None:
    rig = Rig(tmp_path / "link.mcap", transport)
    timing = rig.robot.timing = LinkTiming()
    delay_periods = 5
    try:
        rig.start_moving()
        timing.start()
        rig.periods(20)
        timing.stop()
        rig.periods(1)
        prompt = timing.summary(PERIOD_S)
        rig.robot.inject("delay", delay_periods * PERIOD_S)
        rig.periods(2 * delay_periods)  # the delayed states reach the console
        timing.start()
        rig.periods(20)
        timing.stop()
        rig.periods(delay_periods + 1)
        delayed = timing.summary(PERIOD_S)
    finally:
        rig.close()
    # Stepped by hand, the console answers each state in the same period.
    assert (prompt.states, prompt.answered, prompt.late, prompt.sequence_gaps) == \
        (20, 20, 0, 0)
    assert prompt.latency_us_max == 0.0
    assert delayed.answered == delayed.states == 20
    assert delayed.latency_us_p50 == pytest.approx(delay_periods * PERIOD_S * 1e6)
    assert delayed.latency_us_max == pytest.approx(delay_periods * PERIOD_S * 1e6)
    assert delayed.missed_fraction == 1.0  # every answer came after the robot's next state
