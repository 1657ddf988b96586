"""What the twin looks like, declared once: the markers of one sample (mm, base frame),
their colours, their sizes, their labels and the force scale.

The console's 3D view (server.web.twin_view `TwinView`) and a recording's Foxglove
scene (sessions.foxglove_scene `SceneGeometry`) both draw `twin_markers`, so a recording
opened in Foxglove shows what the console showed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Colour = tuple[int, int, int]

MM_PER_M = 1000.0

# The eye: a translucent globe with an equator and a meridian, so that its turn shows.
EYE_COLOUR: Colour = (235, 215, 205)
EYE_OPACITY = 0.35
EYE_LINE_COLOUR: Colour = (150, 110, 100)
# The trocar's cannula, along the eye's radius through the trocar.
CANNULA_COLOUR: Colour = (120, 120, 130)
# See-through: the RCM point in use and the trocar centre are inside it.
CANNULA_OPACITY = 0.3
CANNULA_RADIUS_MM = 0.6
CANNULA_LENGTH_MM = 3.0
# The tool's shaft, where no robot model is drawn (Foxglove).
TOOL_COLOUR: Colour = (190, 190, 205)
TOOL_RADIUS_MM = 0.155

MARKER_RADIUS_MM = 0.45
PIVOT_RADIUS_MM = 0.8 * MARKER_RADIUS_MM
COLOUR_RCM: Colour = (255, 130, 0)
COLOUR_TROCAR_CENTRE: Colour = (20, 170, 60)
COLOUR_PIVOT: Colour = (200, 40, 200)
COLOUR_TRAIL: Colour = (40, 90, 220)
# An effective pivot this far from the base or more is not drawn (the axis barely turns).
PIVOT_SHOWN_WITHIN_MM = 200.0

# The force on the tool at the trocar: 1 N draws a 15 mm arrow, coloured by the
# thresholds (below beta, above beta, above beta + c).
ARROW_MM_PER_MN = 0.015
ARROW_SHAFT_RADIUS_MM = 0.18
ARROW_HEAD_RADIUS_MM = 0.45
ARROW_HEAD_LENGTH_MM = 0.9
COLOUR_BELOW_BETA: Colour = (46, 160, 67)
COLOUR_ABOVE_BETA: Colour = (230, 160, 20)
COLOUR_ABOVE_BETA_C: Colour = (215, 40, 40)

# The labels: each marker's name at the end of a leader line, laid out for the trocar
# close-up, which looks at the trocar from CLOSE_UP_FROM (unit, base frame: in front, to
# the side and above, so that a force along x or y shows at its length).
CLOSE_UP_FROM = (0.62, -0.62, 0.48)
# The labels' text height in the scene (as their offsets are): readable in the close-up,
# out of the way from afar.
LABEL_HEIGHT_MM = 0.5
LEADER_THICKNESS_MM = 0.06
# A reference arrow of FORCE_SCALE_MN below the trocar, to read the force arrow against.
FORCE_SCALE_MN = 100.0
COLOUR_FORCE_SCALE: Colour = (90, 90, 100)

LEGEND = (
    "**Scene** (mm): orange: RCM point in use; green: true trocar centre; magenta: "
    "effective pivot; arrow: force on the tool at the trocar, 1 N = 15 mm (green < beta "
    "< amber < beta + c < red), beside a grey 100 mN scale; blue: trail of the tool axis "
    "at the trocar; orange line: path of the RCM point in use (it moves in the rcm-shift "
    "module). The labels read best in the *Trocar close-up* view."
)


@dataclass(frozen=True)
class Sphere:
    """A ball marker (mm)."""

    centre_mm: np.ndarray
    radius_mm: float
    colour: Colour


@dataclass(frozen=True)
class Arrow:
    """An arrow from start to end (mm); its head is inside that length."""

    start_mm: np.ndarray
    end_mm: np.ndarray
    colour: Colour

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.end_mm - self.start_mm))


@dataclass(frozen=True)
class Label:
    """A marker's label (`name` identifies it in both renderers): `text` stands at
    `text_mm`, a leader line in the marker's colour runs from there to the marker at
    `at_mm`; `anchor` is the text's side at `text_mm` (viser's label anchors, e.g.
    "center-right": the text ends there)."""

    name: str
    text: str
    at_mm: np.ndarray
    text_mm: np.ndarray
    colour: Colour
    anchor: str


@dataclass(frozen=True)
class TwinMarkers:
    """The markers of one sample: what the operator reads at the trocar."""

    trocar_mm: np.ndarray  # the cannula's centre: the true trocar centre
    cannula_axis: np.ndarray  # unit, outwards along the eye's radius
    trocar_centre: Sphere
    rcm: Sphere  # the RCM point in use
    pivot: Sphere | None  # the effective pivot, while the tool axis turns
    force: Arrow
    axis_at_trocar_mm: np.ndarray  # the tool axis's point nearest the trocar (the trail)
    force_scale: Arrow  # FORCE_SCALE_MN drawn as the force is, beside the trocar
    labels: tuple[Label, ...]  # the markers' names (and the scale's)


def force_band(force_mN: float, beta_mN: float, c_mN: float) -> str:
    """Where |tau| stands against the thresholds, as the force's label says it."""
    if force_mN > beta_mN + c_mN:
        return "above beta + c"
    if force_mN > beta_mN:
        return "above beta"
    return "below beta"


def force_colour(force_mN: float, beta_mN: float, c_mN: float) -> Colour:
    """The arrow's colour for |tau| against the thresholds beta and beta + c."""
    return {"above beta + c": COLOUR_ABOVE_BETA_C, "above beta": COLOUR_ABOVE_BETA,
            "below beta": COLOUR_BELOW_BETA}[force_band(force_mN, beta_mN, c_mN)]


def axis_point_nearest(gimbal_a_mm: np.ndarray, axis: np.ndarray,
                       point_mm: np.ndarray) -> np.ndarray:
    """The point of the tool axis (A, t) nearest to point_mm (mm, base frame)."""
    return gimbal_a_mm + float((point_mm - gimbal_a_mm) @ axis) * axis


def circle_points(radius_mm: float, normal_axis: int, n: int = 72) -> np.ndarray:
    """n + 1 points (closed) of a circle about the origin, normal to a base axis."""
    angles = np.linspace(0.0, 2.0 * np.pi, n + 1)
    ring = np.zeros((n + 1, 3))
    a, b = [i for i in range(3) if i != normal_axis]
    ring[:, a] = radius_mm * np.cos(angles)
    ring[:, b] = radius_mm * np.sin(angles)
    return ring


def close_up_axes() -> tuple[np.ndarray, np.ndarray]:
    """The close-up's screen right and up (unit, base frame): where labels go."""
    towards = -np.asarray(CLOSE_UP_FROM, dtype=float)
    right = np.cross(towards, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, towards)
    return right, up / np.linalg.norm(up)


def _labels(trocar: Sphere, rcm: Sphere, pivot: Sphere | None, force: Arrow,
            force_text: str, scale: Arrow) -> tuple[Label, ...]:
    """The markers' names, to the left of the trocar; the pivot's, the force's value and
    the scale's to the right (the pivot's above, the scale's below)."""
    right, up = close_up_axes()
    labels = [
        Label("rcm_point", "RCM point in use", rcm.centre_mm,
              rcm.centre_mm - 3.2 * right + 1.4 * up, rcm.colour, "center-right"),
        Label("trocar_centre", "true trocar centre", trocar.centre_mm,
              trocar.centre_mm - 3.2 * right - 1.4 * up, trocar.colour, "center-right"),
        Label("force", force_text, force.end_mm, force.end_mm + 2.2 * right + 0.3 * up,
              force.colour, "center-left"),
        Label("force_scale", f"scale {FORCE_SCALE_MN:.0f} mN", scale.end_mm,
              scale.end_mm + 0.3 * right, scale.colour, "center-left"),
    ]
    if pivot is not None:
        labels.insert(2, Label("pivot", "effective pivot", pivot.centre_mm,
                               pivot.centre_mm + 3.2 * right + 1.8 * up, pivot.colour,
                               "center-left"))
    return tuple(labels)


def twin_markers(*, rcm_point_mm: Sequence[float], pivot_mm: Sequence[float] | None,
                 trocar_mm: Sequence[float] | None, trocar_rest_mm: Sequence[float],
                 eye_centre_mm: Sequence[float], gimbal_a_mm: Sequence[float],
                 tool_axis: Sequence[float], force_xyz_mN: Sequence[float],
                 force_norm_mN: float, beta_mN: float, c_mN: float) -> TwinMarkers:
    """The markers of one sample (its fields, as `Sample` names them); a robot's sample
    has no trocar (None): it is drawn at rest."""
    trocar = np.asarray(trocar_rest_mm if trocar_mm is None else trocar_mm, dtype=float)
    outward = trocar - np.asarray(eye_centre_mm, dtype=float)
    at_trocar = axis_point_nearest(np.asarray(gimbal_a_mm, dtype=float),
                                   np.asarray(tool_axis, dtype=float), trocar)
    end = at_trocar + ARROW_MM_PER_MN * np.asarray(force_xyz_mN, dtype=float)
    pivot = None
    if pivot_mm is not None and np.linalg.norm(pivot_mm) < PIVOT_SHOWN_WITHIN_MM:
        pivot = Sphere(np.asarray(pivot_mm, dtype=float), PIVOT_RADIUS_MM, COLOUR_PIVOT)
    trocar_centre = Sphere(trocar, MARKER_RADIUS_MM, COLOUR_TROCAR_CENTRE)
    rcm = Sphere(np.asarray(rcm_point_mm, dtype=float), MARKER_RADIUS_MM, COLOUR_RCM)
    force = Arrow(at_trocar, end, force_colour(force_norm_mN, beta_mN, c_mN))
    right, up = close_up_axes()
    scale_start = trocar + 1.0 * right - 3.0 * up
    scale = Arrow(scale_start, scale_start + ARROW_MM_PER_MN * FORCE_SCALE_MN * right,
                  COLOUR_FORCE_SCALE)
    return TwinMarkers(
        trocar_mm=trocar, cannula_axis=outward / np.linalg.norm(outward),
        trocar_centre=trocar_centre, rcm=rcm, pivot=pivot, force=force,
        axis_at_trocar_mm=at_trocar, force_scale=scale,
        labels=_labels(trocar_centre, rcm, pivot, force,
                       f"force {force_norm_mN:.0f} mN, "
                       f"{force_band(force_norm_mN, beta_mN, c_mN)}", scale))
