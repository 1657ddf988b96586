"""The replay timeline: a recorded session's samples placed by twin time.

Twin time falls back at a recorded reset, so it does not name one sample. `Timeline`
lays the runs (the samples between two resets) end to end: on the timeline a sample is
at its twin time plus its run's offset, each run starting where the previous one ended;
up to the first reset (and in a session without one) the timeline is twin time itself.
Why: docs/modules.md (sessions.player).
"""

from __future__ import annotations

from typing import Any

import numpy as np


class Timeline:
    """The timeline of the samples whose twin times are `t_s` (a run starts after each
    index of `resets_after`, as `StreamedSession.resets_after`).

    position_s: each sample's place on the timeline (s, non-decreasing); run_starts:
    the index of each run's first sample."""

    def __init__(self, t_s: np.ndarray, resets_after: np.ndarray) -> None:
        self.t_s = t_s
        self.run_starts = np.concatenate(([0], np.asarray(resets_after, dtype=int) + 1))
        offsets = np.zeros(len(self.run_starts))
        for k in range(1, len(self.run_starts)):
            first, last = self.run_starts[k], self.run_starts[k] - 1
            offsets[k] = float(t_s[last]) + offsets[k - 1] - float(t_s[first])
        runs = np.zeros(len(t_s), dtype=int)
        runs[self.run_starts[1:]] = 1
        self._run = np.cumsum(runs)
        self.position_s = t_s + offsets[self._run]

    @property
    def start_s(self) -> float:
        return float(self.position_s[0])

    @property
    def end_s(self) -> float:
        return float(self.position_s[-1])

    def run(self, index: int) -> int:
        """The run of sample `index`, from 1."""
        return int(self._run[index]) + 1

    def index_at(self, position_s: float) -> int:
        """The last sample at or before `position_s` on the timeline (0 before the
        first)."""
        return max(0, int(np.searchsorted(self.position_s, position_s, side="right")) - 1)

    def runs(self) -> list[dict[str, Any]]:
        """Each run's start: {timeline_s, t_s} of its first sample."""
        return [{"timeline_s": float(self.position_s[i]), "t_s": float(self.t_s[i])}
                for i in self.run_starts]
