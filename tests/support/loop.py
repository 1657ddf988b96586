"""Sinks and listeners that record what a control loop hands them."""

from __future__ import annotations

from typing import Any

from controller.simulation import Sample


class FakeRecorder:
    """What sessions.recording.Recorder offers the loop: sample() and event()."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.events: list[tuple[str, int, float, dict[str, Any]]] = []

    def sample(self, sample: Sample) -> None:
        self.samples.append(sample)

    def event(self, kind: str, step: int, t_s: float, data: dict[str, Any]) -> None:
        self.events.append((kind, step, t_s, data))
