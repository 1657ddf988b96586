"""Scripted operators (the paper's "master signal set" and the back-and-forth sweep).

A script turns the step index and what happened last step into an OperatorCommand.
The console's virtual master is a third kind of operator and lives in the server.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.step import OperatorCommand


@dataclass(frozen=True)
class Segment:
    """Hold a command for `steps` steps."""

    steps: int
    theta1_rad_s: float = 0.0
    theta2_rad_s: float = 0.0
    insertion_mm_s: float = 0.0


@dataclass(frozen=True)
class Feedback:
    """What the operator sees after a step: joints clamped and the executed angle rates."""

    at_limit: np.ndarray
    theta_rate_rad_s: np.ndarray


class MasterScript:
    """Piecewise-constant master signal; zero after the last segment."""

    def __init__(self, segments: list[Segment]) -> None:
        if not segments:
            raise ValueError("master script needs at least one segment")
        for s in segments:
            if s.steps < 0:
                raise ValueError(f"segment steps must be >= 0, got {s.steps}")
        self.segments = segments
        self.total_steps = sum(s.steps for s in segments)

    def command(self, step: int) -> OperatorCommand:
        remaining = step
        for s in self.segments:
            if remaining < s.steps:
                return OperatorCommand(np.array([s.theta1_rad_s, s.theta2_rad_s]),
                                       s.insertion_mm_s)
            remaining -= s.steps
        return OperatorCommand.zero()

    def done(self, step: int) -> bool:
        return step >= self.total_steps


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
