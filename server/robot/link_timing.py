"""The robot's side of the link's timing: from each STATE's send to the arrival of the
first command that answers it (the command's `ack`, docs/robot-protocol.md).

A driver (`server.robot.fake_robot.FakeRobot`) tells a `LinkTiming` when it hands a
STATE over and when it takes in a console packet; between `start()` and `stop()` the
states sent are measured, and `summary()` gives a `LinkLatency`. All times are the
robot's clock (s in, us out). Why and how: docs/modules.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinkLatency:
    """What the robot saw of the states it sent while measuring. Latencies (us) are
    over the answered states; `late` ones were answered after more than one robot
    period (the robot sampled its next state without that command), `unanswered` ones
    never (the console skipped the state or the command was lost). `sequence_gaps`:
    console packets (of any type) missing from its sequence."""

    states: int
    answered: int
    late: int
    sequence_gaps: int
    latency_us_p50: float
    latency_us_p99: float
    latency_us_p999: float
    latency_us_max: float

    @property
    def unanswered(self) -> int:
        return self.states - self.answered

    @property
    def missed_fraction(self) -> float:
        """Missed or late commands: a fraction of the states sent."""
        return (self.unanswered + self.late) / max(self.states, 1)


class LinkTiming:
    """Records one driver's states and the commands that answer them (not thread-safe
    against itself: the driver's thread calls state_sent and received; start, stop and
    summary may come from another, one at a time)."""

    def __init__(self) -> None:
        self.measuring = False
        self._sent_s: dict[int, float] = {}  # state sequence -> when it was handed over
        self._answered_s: dict[int, float] = {}  # state sequence -> latency (s)
        self._last_console_sequence: int | None = None
        self._gaps = 0

    def start(self) -> None:
        """Measure the states sent from now on (and forget any earlier ones)."""
        self._sent_s.clear()
        self._answered_s.clear()
        self._last_console_sequence = None
        self._gaps = 0
        self.measuring = True

    def stop(self) -> None:
        """Send no more states into the measurement; answers to those sent still count."""
        self.measuring = False

    def state_sent(self, sequence: int, t_s: float) -> None:
        if self.measuring:
            self._sent_s[sequence] = t_s

    def received(self, sequence: int, ack: int | None, t_s: float) -> None:
        """A console packet of `sequence` (a valid one, or a HELLO) arrived at t_s; ack: a
        command's (None for another packet)."""
        last = self._last_console_sequence
        if self.measuring and last is not None:
            ahead = (sequence - last) & 0xFFFFFFFF  # u32, wrapping
            if 0 < ahead < 0x80000000:
                self._gaps += ahead - 1
        self._last_console_sequence = sequence
        if ack is None or ack in self._answered_s:
            return
        sent = self._sent_s.get(ack)
        if sent is not None:
            self._answered_s[ack] = t_s - sent

    def summary(self, period_s: float) -> LinkLatency:
        """The measurement so far; late: answered after more than period_s."""
        latencies_us = np.array(list(self._answered_s.values())) * 1e6
        if len(latencies_us) == 0:
            nan = float("nan")
            return LinkLatency(len(self._sent_s), 0, 0, self._gaps, nan, nan, nan, nan)
        p50, p99, p999 = np.percentile(latencies_us, [50, 99, 99.9])
        return LinkLatency(len(self._sent_s), len(latencies_us),
                           int(np.sum(latencies_us > period_s * 1e6)), self._gaps,
                           float(p50), float(p99), float(p999), float(latencies_us.max()))
