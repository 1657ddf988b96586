"""controller.bounds: a value's range, checked at its ends, and its labels."""

from __future__ import annotations

import math

import pytest

from controller.bounds import Bounds


def test_closed_ends_take_the_end_and_refuse_beyond() -> None:
    bounds = Bounds("a rate", "rad/s", -0.5, 0.5)
    for value in (-0.5, 0.0, 0.5, 0):
        bounds.check("rate", value)
    for value in (-0.5000001, 0.5000001, 1e9):
        with pytest.raises(ValueError, match=r"rate must be in \[-0.5, 0.5\] rad/s"):
            bounds.check("rate", value)


def test_open_ends_refuse_the_end() -> None:
    bounds = Bounds("a depth", "mm", 0.0, 100.0, open_low=True, open_high=True)
    bounds.check("depth", 1e-9)
    for value in (0.0, 100.0):
        with pytest.raises(ValueError, match=r"\(0, 100\) mm"):
            bounds.check("depth", value)


@pytest.mark.parametrize("value", [True, "1", None, math.nan, math.inf, [1.0]])
def test_only_finite_numbers_are_numbers(value: object) -> None:
    with pytest.raises(ValueError, match="depth must be"):
        Bounds("a depth", "mm", 0.0, 100.0).check("depth", value)


def test_choices_take_only_a_choice() -> None:
    bounds = Bounds("a strategy", choices=("fixed", "adaptive"))
    bounds.check("strategy", "fixed")
    with pytest.raises(ValueError, match="unknown strategy 'x'; choose one of fixed, adaptive"):
        bounds.check("strategy", "x")


def test_labels_carry_the_unit_when_there_is_one() -> None:
    assert Bounds("threshold", "mN", symbol="beta").label == "beta (mN)"
    assert Bounds("learning rate", symbol="l_r").label == "l_r"
    assert Bounds("threshold", "mN").description == "threshold (mN)"
    assert Bounds("x", low=None, high=3.0).range_text() == "[-inf, 3]"
