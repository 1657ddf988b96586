"""server.web.scene_demand: the pages' 3D view modes and the pose rate they need."""

from __future__ import annotations

import re

import pytest

from server.web.app import web_assets_dir
from server.web.scene_demand import (
    LIGHT_POSE_RATE_HZ,
    MAX_SCENE_MESSAGE_BYTES,
    OFF_POSE_RATE_HZ,
    SCENE_MODES,
    SceneDemand,
    scene_mode_of,
)

FULL_HZ = 30.0


@pytest.mark.parametrize("mode", ["live", "light", "off"])
def test_a_page_says_its_mode_in_one_small_json_message(mode: str) -> None:
    assert scene_mode_of(f'{{"scene_mode": "{mode}"}}') == mode


@pytest.mark.parametrize("text", [
    "", "hello", "[]", '"light"', '{"scene_mode": "bright"}', '{"scene_mode": 1}',
    '{"scene_mode": "off", "more": 1}', '{"mode": "off"}',
    '{"scene_mode": "off"}' + " " * MAX_SCENE_MESSAGE_BYTES,
])
def test_anything_else_is_refused_with_what_is_expected(text: str) -> None:
    with pytest.raises(ValueError, match="stream message must be"):
        scene_mode_of(text)


def demand_of(*modes: str | None) -> SceneDemand:
    demand = SceneDemand()
    for mode in modes:
        token = demand.join()
        if mode is not None:
            demand.say(token, mode)
    return demand


@pytest.mark.parametrize(("modes", "rate_hz"), [
    ((), FULL_HZ),                        # nobody on the stream: as configured
    (("live",), FULL_HZ),
    ((None,), FULL_HZ),                   # a page that has not said: drawn live
    (("light", "live"), FULL_HZ),         # any live page has it all
    (("light", None), FULL_HZ),
    (("light",), LIGHT_POSE_RATE_HZ),
    (("light", "off"), LIGHT_POSE_RATE_HZ),
    (("off",), OFF_POSE_RATE_HZ),
    (("off", "off"), OFF_POSE_RATE_HZ),
])
def test_the_pose_rate_is_the_largest_any_page_needs(modes: tuple[str | None, ...],
                                                     rate_hz: float) -> None:
    assert demand_of(*modes).pose_rate_hz(FULL_HZ, scene_clients=len(modes)) == rate_hz


def test_a_scene_client_without_its_page_is_drawn_live() -> None:
    assert demand_of("off").pose_rate_hz(FULL_HZ, scene_clients=2) == FULL_HZ


def test_a_page_that_leaves_or_changes_its_mode_counts_no_more() -> None:
    demand = SceneDemand()
    light, live = demand.join(), demand.join()
    demand.say(light, "light")
    demand.say(live, "live")
    assert demand.pose_rate_hz(FULL_HZ, 2) == FULL_HZ
    demand.leave(live)
    assert demand.pose_rate_hz(FULL_HZ, 1) == LIGHT_POSE_RATE_HZ
    demand.say(light, "off")
    assert demand.pose_rate_hz(FULL_HZ, 1) == OFF_POSE_RATE_HZ
    demand.say(live, "live")  # said after it left: nothing changes
    assert demand.pose_rate_hz(FULL_HZ, 1) == OFF_POSE_RATE_HZ
    with pytest.raises(ValueError, match="mode must be one of"):
        demand.say(light, "bright")


def test_never_above_the_configured_rate() -> None:
    assert demand_of("light").pose_rate_hz(2.0, 1) == 2.0


def test_the_page_and_its_pacer_name_the_same_modes() -> None:
    # Three spellings across languages: the pacer's MODES, the header's options, ours.
    assets = web_assets_dir()
    pacer = re.search(r"const MODES = \[([^\]]*)\]", (assets / "scene_pacing.js").read_text())
    assert pacer is not None
    assert tuple(re.findall(r'"(\w+)"', pacer.group(1))) == SCENE_MODES
    select = re.search(r'<select id="scene-mode".*?</select>',
                       (assets / "index.html").read_text(), re.S)
    assert select is not None
    assert tuple(re.findall(r'<option value="(\w+)"', select.group(0))) == SCENE_MODES
