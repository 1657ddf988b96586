"""The console's 3D view on a viser server of its own, for tests that draw samples."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import viser

from controller.kinematics import HpsmKinematics
from controller.scenario import load_scenario
from server.web.twin_view import TwinView


@contextlib.contextmanager
def twin_view(scenario_name: str = "phantom-master-slave") -> Iterator[TwinView]:
    """A TwinView of the scenario's eye on a viser server bound to 127.0.0.1 (a free
    port), stopped on exit."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield TwinView(server, HpsmKinematics(None), load_scenario(scenario_name).plant.eye)
    finally:
        server.stop()
