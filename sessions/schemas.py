"""The channels of a session recording and the JSON schema of each.

Every message is JSON (`message_encoding = "json"`) with a JSON schema
(`schema encoding = "jsonschema"`). Topics:

- `/rcm/sample` (`rcm.Sample`): one loop sample, exactly `Sample.to_dict()`
  (controller units: mm, mN, rad, s; base frame unless named abc = sensor frame).
- `/rcm/event` (`rcm.Event`): an operator action or a scenario event (controller.events EventKind).
- `/tf` (`foxglove.FrameTransform`): frames `tool` and `eye` in `base`, in metres.
- `/scene` (`foxglove.SceneUpdate`): the twin's markers as the console draws them
  (sessions.foxglove_scene), in metres (Foxglove's 3D panel works in metres).

The two Foxglove schemas are the official text (sessions.foxglove_schemas).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from controller.events import EventKind
from controller.step import MODULES
from sessions.foxglove_schemas import (
    FRAME_TRANSFORM_NAME,
    FRAME_TRANSFORM_SCHEMA_TEXT,
    SCENE_UPDATE_NAME,
    SCENE_UPDATE_SCHEMA_TEXT,
)

SAMPLE_TOPIC = "/rcm/sample"
EVENT_TOPIC = "/rcm/event"
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"

SESSION_METADATA_NAME = "rcm.session"
SUMMARY_METADATA_NAME = "rcm.session.summary"
RECOVERY_METADATA_NAME = "rcm.recovery"


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _vector(n: int, description: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
            "description": description}


def _or_null(schema: dict[str, Any]) -> dict[str, Any]:
    """A value only the twin knows: null in a robot's samples
    (controller.simulation.TWIN_ONLY_FIELDS)."""
    return {"anyOf": [schema, {"type": "null"}],
            "description": schema["description"] + " (null for a robot: twin only)"}


def _object(properties: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "object", "description": description, "properties": properties,
            "required": list(properties)}


SAMPLE_SCHEMA: dict[str, Any] = {
    "title": "rcm.Sample",
    **_object({
        "step": {"type": "integer", "minimum": 0,
                 "description": "step index since the last reset"},
        "t_s": _number("twin time of the step, s"),
        "q_mm": _vector(5, "joint positions q1..q5, mm"),
        "qdot_cmd_mm_s": _vector(5, "commanded joint velocities, mm/s"),
        "force_mN": _object({
            "a": _number("sensor frame a, mN"), "b": _number("sensor frame b, mN"),
            "c": _number("sensor frame c, mN"), "x": _number("base frame x, mN"),
            "y": _number("base frame y, mN"), "z": _number("base frame z, mN"),
            "norm": _number("|tau|, mN"),
        }, "measured trocar force tau_abc, tau_xyz and |tau|"),
        "true_force_mN": _or_null(_vector(3, "noise-free force of the trocar on the tool, "
                                          "mN")),
        "theta_rad": _vector(2, "RCM angles theta1, theta2, rad"),
        "theta_rate_rad_s": _vector(2, "commanded angle rates after the strategy, rad/s"),
        "rcm_point_mm": _vector(3, "RCM point in use, mm"),
        "pivot_mm": {"anyOf": [_vector(3, "effective pivot, mm"), {"type": "null"}],
                     "description": "effective pivot of the commanded motion, mm "
                                    "(null when the axis does not rotate)"},
        "trocar_mm": _or_null(_vector(3, "true trocar centre, mm")),
        "tip_mm": _vector(3, "tool tip, mm"),
        "gimbal_a_mm": _vector(3, "lower gimbal A, mm"),
        "tool_axis": _vector(3, "unit tool axis (pointing into the eye)"),
        "rcm_error_mm": _or_null(_number("lateral distance from the tool axis to the "
                                         "trocar, mm")),
        "eye_rotation": _or_null({"type": "array", "minItems": 3, "maxItems": 3,
                                  "items": _vector(3, "row"),
                                  "description": "eye orientation, 3x3 rotation matrix "
                                                 "(rows)"}),
        "master": _object({
            "theta1_rad_s": _number("commanded theta1 rate, rad/s"),
            "theta2_rad_s": _number("commanded theta2 rate, rad/s"),
            "insertion_mm_s": _number("commanded insertion speed, mm/s"),
        }, "the operator's (master) command given to this step"),
        "strategy": {"type": "string", "enum": ["fixed", "adaptive", "airs"]},
        "module": {"type": "string",
                   "enum": list(MODULES)},
        "learning": {"type": "boolean", "description": "W and b updated this step"},
        "kappa_norm": _number("Frobenius norm of kappa(q), mm/rad"),
        "at_limit": {"type": "array", "items": {"type": "boolean"}, "minItems": 5,
                     "maxItems": 5, "description": "joints clamped at a limit this step"},
    }, "One control-loop sample of the RCM console (Sample.to_dict()). Units in the names; "
       "base frame (z up) unless the name says abc (sensor frame)."),
}

EVENT_SCHEMA: dict[str, Any] = {
    "title": "rcm.Event",
    **_object({
        "kind": {"type": "string", "enum": [kind.value for kind in EventKind]},
        "step": {"type": "integer", "minimum": 0,
                 "description": "the event took effect before the sample of this step"},
        "t_s": _number("twin time when the event took effect, s"),
        "data": {"type": "object", "description": "kind-specific values (see "
                 "controller.events EventKind)"},
    }, "An operator action or scenario event during a session."),
}


@dataclass(frozen=True)
class ChannelSpec:
    """A channel: its topic, schema name and schema text (JSON schema, UTF-8)."""

    topic: str
    schema_name: str
    schema_text: str

    @property
    def schema(self) -> dict[str, Any]:
        return json.loads(self.schema_text)


CHANNELS = (
    ChannelSpec(SAMPLE_TOPIC, "rcm.Sample", json.dumps(SAMPLE_SCHEMA, indent=2)),
    ChannelSpec(EVENT_TOPIC, "rcm.Event", json.dumps(EVENT_SCHEMA, indent=2)),
    ChannelSpec(TF_TOPIC, FRAME_TRANSFORM_NAME, FRAME_TRANSFORM_SCHEMA_TEXT),
    ChannelSpec(SCENE_TOPIC, SCENE_UPDATE_NAME, SCENE_UPDATE_SCHEMA_TEXT),
)
