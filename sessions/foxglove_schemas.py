"""Foxglove's official JSON schemas for the 3D channels, verbatim (package data).

`foxglove/FrameTransform.json` and `foxglove/SceneUpdate.json` are the `@foxglove/schemas`
package's, version 2.1.0 (npm; generated from the foxglove-sdk repository's
`schemas/jsonschema/*.json`; MIT licence, copyright Foxglove Technologies Inc.). Every
recording holds their text as the schema data of the channels with these well-known
names, so that Foxglove and Lichtblick draw them in their 3D panel. Do not edit them by
hand: refresh them from a newer package release.
"""

from importlib import resources

FRAME_TRANSFORM_NAME = "foxglove.FrameTransform"
SCENE_UPDATE_NAME = "foxglove.SceneUpdate"


def _schema_text(name: str) -> str:
    return (resources.files("sessions") / "foxglove" / f"{name}.json").read_bytes().decode()


FRAME_TRANSFORM_SCHEMA_TEXT = _schema_text("FrameTransform")
SCENE_UPDATE_SCHEMA_TEXT = _schema_text("SceneUpdate")
