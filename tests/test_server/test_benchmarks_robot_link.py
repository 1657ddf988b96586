"""`rcm-console bench --robot-link`'s measurement, in real time over UDP: a delay the
fake robot injects in its states shows in the latency the robot measures (a couple of
seconds of link each way; the bounds check that the delay is seen, not timings)."""

from __future__ import annotations

import pytest

from server.benchmarks.robot_link import robot_link

DELAY_S = 0.1  # far above the noise of a loaded machine, below the console's 0.25 s


@pytest.mark.slow
def test_a_delay_injected_by_the_robot_raises_the_measured_latency_by_as_much() -> None:
    prompt = robot_link("udp", 2.0)
    delayed = robot_link("udp", 2.0, faults=(f"delay={DELAY_S}",))
    assert prompt.answered >= 20 and delayed.answered >= 20  # few on a loaded machine
    # An answer cannot come before the state it answers reached the console.
    assert delayed.latency_us_p50 >= DELAY_S * 1e6
    rise_s = (delayed.latency_us_p50 - prompt.latency_us_p50) / 1e6
    assert 0.5 * DELAY_S <= rise_s <= 3 * DELAY_S, (prompt, delayed)
    assert delayed.missed_fraction == 1.0  # each answer came after the robot's next state
