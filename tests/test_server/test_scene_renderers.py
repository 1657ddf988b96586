"""One scene, two renderers: a recording of the paper signal set, opened as Foxglove's
`SceneUpdate`, draws every marker where, as large and in the colour the console's viser
view (server.web.twin_view `TwinView`) draws it for the same sample, and the same labels
and force scale."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from support.scene import twin_view
from support.sessions import scripted_session

from server.web.twin_view import TwinView
from sessions.reader import SessionReader, sample_from_dict
from sessions.scene import COLOUR_ABOVE_BETA, COLOUR_ABOVE_BETA_C, COLOUR_BELOW_BETA
from sessions.schemas import SAMPLE_TOPIC, SCENE_TOPIC

MM_PER_M = 1000.0


@pytest.fixture(scope="module")
def view() -> Iterator[TwinView]:
    with twin_view() as shown:
        yield shown


def _mm(vector: dict[str, float]) -> np.ndarray:
    return np.array([vector["x"], vector["y"], vector["z"]]) * MM_PER_M


def _rgb(colour: dict[str, float]) -> tuple[int, int, int]:
    return tuple(round(colour[k] * 255) for k in "rgb")  # type: ignore[return-value]


def _frames(path: Path) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(sample, scene) of every scene message, with the sample of its log time."""
    pairs = []
    latest: dict[int, dict[str, Any]] = {}
    with SessionReader(path) as reader:
        for topic, message in reader.messages((SAMPLE_TOPIC, SCENE_TOPIC)):
            decoded = json.loads(message.data)
            if topic == SAMPLE_TOPIC:
                latest = {message.log_time: decoded}
            elif message.log_time in latest:
                pairs.append((latest[message.log_time], decoded))
    return pairs


def _entity(scene: dict[str, Any], entity_id: str) -> dict[str, Any]:
    return next(e for e in scene["entities"] if e["id"] == entity_id)


def _same_arrow(arrow: dict[str, Any], handle: Any) -> None:
    """A Foxglove arrow (along its x) and a viser one: same start, end, size, colour."""
    (start, end), = handle.points
    pose = arrow["pose"]
    q = pose["orientation"]
    rotation = pin.Quaternion(q["w"], q["x"], q["y"], q["z"]).toRotationMatrix()
    length_mm = (arrow["shaft_length"] + arrow["head_length"]) * MM_PER_M
    np.testing.assert_allclose(_mm(pose["position"]), start, atol=1e-4)
    np.testing.assert_allclose(_mm(pose["position"]) + rotation[:, 0] * length_mm, end,
                               atol=1e-4)
    assert arrow["shaft_diameter"] * MM_PER_M == pytest.approx(2 * handle.shaft_radius)
    assert arrow["head_diameter"] * MM_PER_M == pytest.approx(2 * handle.head_radius)
    assert _rgb(arrow["color"]) == tuple(int(v) for v in np.ravel(handle.colors)[:3])


def test_a_recorded_signal_set_looks_in_foxglove_as_in_the_console(
        tmp_path: Path, view: TwinView) -> None:
    path = tmp_path / "signal-set.mcap"
    scenario, _ = scripted_session(path)
    beta, c = scenario.controller.beta_mN, scenario.controller.c_mN
    frames = _frames(path)
    assert len(frames) > 50
    colours_seen = set()
    for sample, scene in frames:
        view._draw(sample_from_dict(sample), beta, c)
        view.settle()  # the labels and leaders as well (they may wait for DECOR_PERIOD_S)
        # The RCM point in use, the trocar centre and the pivot: same place, size, colour.
        for entity_id, handle in (("rcm_point", view.rcm_marker),
                                  ("trocar_centre", view.trocar_centre)):
            (sphere,) = _entity(scene, entity_id)["spheres"]
            np.testing.assert_allclose(_mm(sphere["pose"]["position"]), handle.position,
                                       atol=1e-6)
            assert sphere["size"]["x"] * MM_PER_M == pytest.approx(2 * handle.radius)
            assert _rgb(sphere["color"]) == tuple(handle.color)
        pivots = _entity(scene, "pivot")["spheres"]
        assert bool(pivots) == view.pivot_marker.visible
        if pivots:
            np.testing.assert_allclose(_mm(pivots[0]["pose"]["position"]),
                                       view.pivot_marker.position, atol=1e-6)
            assert _rgb(pivots[0]["color"]) == tuple(view.pivot_marker.color)
        # The labels: the same texts at the same places, leader lines to the same markers.
        texts = _entity(scene, "labels")["texts"]
        shown = {name: handle for name, handle in view.labels.items() if handle.visible}
        assert sorted(t["text"] for t in texts) == sorted(h.text for h in shown.values())
        assert {"RCM point in use", "true trocar centre"} <= {t["text"] for t in texts}
        assert bool(pivots) == ("pivot" in shown)
        by_text = {h.text: h for h in shown.values()}
        for text in texts:
            handle = by_text[text["text"]]
            np.testing.assert_allclose(_mm(text["pose"]["position"]), handle.position,
                                       atol=1e-4)
            assert text["font_size"] * MM_PER_M == pytest.approx(handle.font_scene_height)
        leaders = [[_mm(p) for p in line["points"]] for line in
                   _entity(scene, "labels")["lines"]]
        np.testing.assert_allclose(np.array(leaders), view.leaders.points, atol=1e-4)
        # The force scale: the same reference arrow.
        (scale,) = _entity(scene, "force_scale")["arrows"]
        _same_arrow(scale, view.force_scale)
        # The force arrow: same start, end and colour (Foxglove's points along its x).
        arrows = _entity(scene, "force")["arrows"]
        (start, end), = view.force_arrow.points
        if not arrows:
            assert np.linalg.norm(end - start) <= 1.001e-3
            continue
        (arrow,) = arrows
        _same_arrow(arrow, view.force_arrow)
        colours_seen.add(_rgb(arrow["color"]))
        # The cannula: at the trocar, as wide and as long.
        (cylinder,) = _entity(scene, "cannula")["cylinders"]
        np.testing.assert_allclose(_mm(cylinder["pose"]["position"]), view.cannula.position,
                                   atol=1e-6)
        assert cylinder["size"]["x"] * MM_PER_M == pytest.approx(2 * view.cannula.radius)
        assert cylinder["size"]["z"] * MM_PER_M == pytest.approx(view.cannula.height)
        assert _rgb(cylinder["color"]) == tuple(view.cannula.color)
    # The paper's signal set crosses beta: the arrow's colour follows it in both.
    assert COLOUR_BELOW_BETA in colours_seen
    assert colours_seen & {COLOUR_ABOVE_BETA, COLOUR_ABOVE_BETA_C}
