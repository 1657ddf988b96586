"""controller.requests and controller.params PARAMS: each definition checks its values
at its bounds, pickles as it is, and names one route."""

from __future__ import annotations

import dataclasses
import math
import pickle

import pytest

from controller.bounds import Bounds
from controller.params import PARAMS, ControllerParams
from controller.requests import (
    REQUESTS,
    EStop,
    PlayPreset,
    Request,
    RotateEye,
    SetMaster,
    SetParams,
)


def _bounded_fields(request: type[Request]) -> list[tuple[str, Bounds]]:
    return [(f.name, f.metadata["bounds"]) for f in dataclasses.fields(request)
            if "bounds" in f.metadata and "size" not in f.metadata]


# The values a request without a default needs.
REQUIRED = {PlayPreset: {"name": "signal-set"}, RotateEye: {"angle_rad": 0.1}}


def _valid(request: type[Request], source: str = "api") -> Request:
    """A request of this kind with valid values (its defaults, REQUIRED's)."""
    return request(**REQUIRED.get(request, {}), source=source)


@pytest.mark.parametrize("request_type", REQUESTS, ids=lambda r: r.__name__)
def test_each_request_pickles_as_it_is_and_checks_its_defaults(
        request_type: type[Request]) -> None:
    made = _valid(request_type)
    made.check()
    again = pickle.loads(pickle.dumps(made))
    assert again == made and type(again) is request_type
    assert made.source == "api" and _valid(request_type, "panel").source == "panel"


@pytest.mark.parametrize("request_type", REQUESTS, ids=lambda r: r.__name__)
def test_each_bounded_field_takes_its_ends_and_refuses_just_beyond(
        request_type: type[Request]) -> None:
    for name, bounds in _bounded_fields(request_type):
        assert bounds.low is not None and bounds.high is not None
        for end in (bounds.low, bounds.high):
            dataclasses.replace(_valid(request_type), **{name: end}).check()
        for beyond in (bounds.low - 1e-9 * (1 + abs(bounds.low)),
                       bounds.high + 1e-9 * (1 + abs(bounds.high)), math.nan, True):
            with pytest.raises(ValueError, match=name):
                dataclasses.replace(_valid(request_type), **{name: beyond}).check()


def test_an_axis_is_three_finite_components_one_not_small() -> None:
    RotateEye(0.1, (0.0, -2e-6, 1e-9)).check()
    for axis, why in (((9e-7, 9e-7, 9e-7), "at least 1e-06"), ((1.0, 0.0), "3 components"),
                      ((1.0, math.inf, 0.0), "finite"), ((2000.0, 0.0, 0.0), "-1000")):
        with pytest.raises(ValueError, match=why):
            RotateEye(0.1, axis).check()  # type: ignore[arg-type]


def test_params_changes_are_checked_against_params() -> None:
    SetParams({"beta_mN": 0.0, "strategy": "airs"}).check()
    SetParams().check()  # no change is a valid change
    for changes, why in (({"beta_mN": -1.0}, "beta_mN must be in"),
                         ({"strategy": "magic"}, "unknown strategy"),
                         ({"no_such": 1.0}, "unknown controller parameter: no_such")):
        with pytest.raises(ValueError, match=why):
            SetParams(changes).check()


def test_a_preset_name_is_one_to_64_characters() -> None:
    for name in ("", "x" * 65):
        with pytest.raises(ValueError, match="1 to 64"):
            PlayPreset(name).check()


def test_requests_name_one_route_each_and_say_whether_they_move() -> None:
    routes = [(r.method, r.path) for r in REQUESTS]
    assert len(set(routes)) == len(routes)
    assert all(r.summary() and not r.summary().endswith(".") for r in REQUESTS)
    assert not SetMaster().moves() and SetMaster(0.0, 0.1).moves()
    assert RotateEye(0.1).moves() and not EStop().moves()


def test_params_bounds_cover_every_parameter_and_its_default() -> None:
    names = [f.name for f in dataclasses.fields(ControllerParams)]
    assert list(PARAMS) == names
    defaults = ControllerParams()
    for name, bounds in PARAMS.items():
        bounds.check(name, getattr(defaults, name))
        if bounds.slider is not None:
            low, high = bounds.slider
            bounds.check(name, low)
            bounds.check(name, high)
            assert bounds.step is not None and 0 < bounds.step < high - low


def test_params_are_checked_against_their_bounds_when_made() -> None:
    with pytest.raises(ValueError, match=r"beta_mN must be in \[0, 10000\] mN"):
        ControllerParams(beta_mN=10_001.0)
    with pytest.raises(ValueError, match=r"rcm_depth_mm must be in \(0, 100\) mm"):
        ControllerParams(rcm_depth_mm=0.0)
