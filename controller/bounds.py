"""What one operator-set value may be: its unit, its range, its meaning, how to show it.

A `Bounds` is declared once, beside the value it bounds (`controller.params.PARAMS`, the
fields of `controller.requests`); the API bodies, the panel and the checks here are all
made from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Bounds:
    """A number in [low, high] (an end excluded if open), or one of `choices`."""

    meaning: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    choices: tuple[str, ...] | None = None
    # How the console's panel shows it: a short symbol, a slider range and a step.
    symbol: str = ""
    slider: tuple[float, float] | None = None
    step: float | None = None

    @property
    def label(self) -> str:
        """The panel's label: "beta (mN)"."""
        symbol = self.symbol or self.meaning
        return f"{symbol} ({self.unit})" if self.unit else symbol

    @property
    def description(self) -> str:
        """One line for a schema: the meaning, with the unit."""
        return f"{self.meaning} ({self.unit})" if self.unit else self.meaning

    def range_text(self) -> str:
        """The range as an interval: "[0, 10000]", "(0, 100)"."""
        low = "-inf" if self.low is None else f"{self.low:g}"
        high = "inf" if self.high is None else f"{self.high:g}"
        return f"{'(' if self.open_low else '['}{low}, {high}{')' if self.open_high else ']'}"

    def check(self, name: str, value: Any) -> None:
        """Raise ValueError with one line if `value` is not one this allows."""
        if self.choices is not None:
            if value not in self.choices:
                raise ValueError(f"unknown {name} {value!r}; choose one of "
                                 f"{', '.join(self.choices)}")
            return
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
        below = self.low is not None and (value <= self.low if self.open_low
                                          else value < self.low)
        above = self.high is not None and (value >= self.high if self.open_high
                                           else value > self.high)
        if below or above:
            raise ValueError(f"{name} must be in {self.range_text()}"
                             f"{' ' + self.unit if self.unit else ''}, got {value!r}")
