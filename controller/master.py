"""Scripted operators (the paper's "master signal set" and the back-and-forth sweep).

A script turns the twin time and what happened last step into an OperatorCommand; its
segments last so many seconds, so one script is the same experiment at any step.
The console's virtual master is a third kind of operator and lives in the server.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.clock import TIME_TOLERANCE_S
from controller.step import OperatorCommand


@dataclass(frozen=True)
class Segment:
    """Hold a command for `duration_s` seconds of twin time."""

    duration_s: float
    theta1_rad_s: float = 0.0
    theta2_rad_s: float = 0.0
    insertion_mm_s: float = 0.0




@dataclass(frozen=True)
class Feedback:
    """What the operator sees after a step: joints clamped and the executed angle rates."""

    at_limit: np.ndarray
    theta_rate_rad_s: np.ndarray


def _held_command(segment: Segment) -> OperatorCommand:
    rates = np.array([segment.theta1_rad_s, segment.theta2_rad_s])
    rates.flags.writeable = False
    return OperatorCommand(rates, segment.insertion_mm_s)


class MasterScript:
    """Piecewise-constant master signal over twin time; zero after the last segment."""

    def __init__(self, segments: list[Segment]) -> None:
        if not segments:
            raise ValueError("master script needs at least one segment")
        for s in segments:
            if not s.duration_s >= 0:
                raise ValueError(f"segment duration_s must be >= 0, got {s.duration_s}")
        self.segments = segments
        self.ends_s = np.cumsum([s.duration_s for s in segments])
        self.duration_s = float(self.ends_s[-1])
        # Each segment's command made once, read-only (it goes into every sample of its
        # segment), with the segment's end as a Python float: command() runs every step.
        self._commands = [(end_s - TIME_TOLERANCE_S, _held_command(s))
                          for s, end_s in zip(segments, self.ends_s.tolist(), strict=True)]

    def command(self, t_s: float) -> OperatorCommand:
        """The command at twin time t_s (from the script's start)."""
        for until_s, command in self._commands:
            if t_s < until_s:
                return command
        return OperatorCommand.zero()

    def done(self, t_s: float) -> bool:
        return t_s >= self.duration_s - TIME_TOLERANCE_S


class SweepOperator:
    """Back and forth at constant angular rates (Fig. 6-7 protocol).

    A leg ends when any joint reaches its bound, or when the motion along the leg
    stalls or reverses (what AIRS does to a motion into force); the operator then
    reverses. The sweep is done after `legs` reversals.
    """

    def __init__(self, theta_rad_s: tuple[float, float], legs: int) -> None:
        if legs < 1:
            raise ValueError(f"sweep legs must be >= 1, got {legs}")
        self.rate = np.asarray(theta_rad_s, dtype=float)
        if not np.linalg.norm(self.rate) > 0:
            raise ValueError("sweep theta_rad_s must not be zero")
        self.legs = legs
        self.direction = 1.0
        self.reversals = 0

    def command(self) -> OperatorCommand:
        return OperatorCommand(self.direction * self.rate, 0.0)

    def observe(self, feedback: Feedback) -> None:
        progress = float(self.direction * self.rate @ feedback.theta_rate_rad_s)
        if feedback.at_limit.any() or progress <= 0.0:
            self.direction = -self.direction
            self.reversals += 1

    def done(self) -> bool:
        return self.reversals >= self.legs
