"""The plant interface of the control loop, and the in-process digital twin behind it.

A *plant* (`Plant`) is what the loop drives: the twin in this process (`TwinPlant`, the
default) or a robot over the network (`server.robot.network_plant.NetworkPlant`). Once
per period the loop calls, in this order: `read()` (the newest `PlantReading`, None:
none yet), after the supervisor's check `set_stop(estop)`, then after the controller
`set_enabled(motion_allowed)` and `command(qdot_mm_s)`; `health()` (a `PlantHealth`)
whenever it likes. A plant never blocks, except in `PacingPlant.wait_for_reading`: a
robot whose readings pace the loop. Units: mm, mm/s, mN, s; joints q1..q5 as in
controller.kinematics; the force in the sensor frame (abc). Why and how: docs/modules.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from controller.scenario import Scenario
from controller.simulation import Simulation, TwinTruth
from controller.twin.eye import Contact
from controller.twin.plant import PlantState, advance, observe


@dataclass(frozen=True)
class PlantReading:
    """One reading of the plant.

    q_mm: joint positions; tau_abc_mN: the force sensor, sensor frame.
    t_s: time of the step this reading starts (the loop's time base: step * period).
    age_periods: how many loop periods old the reading is (0 = taken for this step).
        A network plant measures it by the command round trip (see
        docs/robot-protocol.md), so a delayed stream counts as old.
    age_s: the same in seconds (since the command the reading acknowledges was sent).
    at_limit: joints the plant reports stopped at a limit (moving outward).
    robot_fault: the plant reports a fault of its own (a robot-side stop).
    truth: what only a simulated plant knows (None for a robot).
    """

    q_mm: np.ndarray
    tau_abc_mN: np.ndarray
    t_s: float
    age_periods: int = 0
    age_s: float = 0.0
    at_limit: np.ndarray = field(default_factory=lambda: np.zeros(5, dtype=bool))
    robot_fault: bool = False
    truth: TwinTruth | None = None


@dataclass(frozen=True)
class PlantHealth:
    """How the plant's link is doing.

    connected: data can flow (the twin always; a network plant while valid states
    arrive). robot_session: the robot's session id (changes when the robot restarts;
    kept out of `to_dict`, which every viewer sees, since it helps forge packets);
    restarts: how many times it changed. counters: packets received, sent, rejected
    (by reason), missed (sequence gaps). detail: a line for the operator.
    authenticated: the link authenticates its packets (robot protocol version 2).
    robot_stop_latched: the robot reports its own stop latch set (None: no report).
    """

    kind: str
    address: str = ""
    connected: bool = True
    robot_session: int | None = None
    restarts: int = 0
    counters: dict[str, Any] = field(default_factory=dict)
    detail: str = ""
    authenticated: bool | None = None
    robot_stop_latched: bool | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "address": self.address, "connected": self.connected,
                "restarts": self.restarts, "counters": self.counters,
                "detail": self.detail, "authenticated": self.authenticated,
                "robot_stop_latched": self.robot_stop_latched}


class Plant(Protocol):
    """What the control loop needs of a plant (see the module docstring)."""

    kind: str          # "twin", "udp" or "tcp"
    period_s: float    # the loop period the plant is stepped at (s)

    @property
    def step_index(self) -> int:
        """Index of the next step (the sample it produces will carry it)."""
        ...

    @property
    def t_s(self) -> float:
        """Time of the next step (s)."""
        ...

    def read(self) -> PlantReading | None:
        """The newest valid reading, or None when there has been none."""
        ...

    def set_enabled(self, enabled: bool) -> None:
        """Allow motion, or hold the joints whatever `command` is given."""
        ...

    def set_stop(self, latched: bool) -> None:
        """The operator's e-stop is latched (a robot sets its own stop latch)."""
        ...

    def command(self, qdot_mm_s: np.ndarray) -> np.ndarray:
        """Send this step's joint velocities; returns the joints stopped at a limit
        (as far as the plant knows now). Ends the step."""
        ...

    def health(self) -> PlantHealth:
        ...

    def close(self) -> None:
        ...


@runtime_checkable
class PacingPlant(Plant, Protocol):
    """A plant whose readings may pace the loop (a robot that streams its state): the
    loop waits for the next one and steps as soon as it is in."""

    @property
    def paces(self) -> bool:
        """Its readings pace the loop now (they come once per loop period)."""
        ...

    def wait_for_reading(self, timeout_s: float) -> bool:
        """Block up to timeout_s until a reading newer than the last `read()`'s is in;
        True if one is."""
        ...


class PlantFactory(Protocol):
    """What builds a loop's plant other than the twin, in the loop's process (so it
    must pickle); the loop knows no adapter by name."""

    @property
    def kind(self) -> str:
        """The plant's `kind` ("udp", "tcp"), known before it is built."""
        ...

    def build(self, scenario: Scenario) -> Plant:
        """The plant, stepped at `scenario.step_s`, for the robot of `scenario`."""
        ...


class TwinPlant:
    """The digital twin as a plant. Its state is `sim`'s (plant_state, events, rng,
    step_index), so that whatever reads the Simulation (the sessions' snapshot) sees it
    as the loop leaves it; `read` + `command` take exactly the steps `Simulation.step`
    takes, sensor noise included."""

    kind = "twin"

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        self.period_s = float(sim.step_s)
        self.enabled = True
        self._pending: tuple[PlantState, Contact] | None = None
        self._health = PlantHealth(kind=self.kind, address="in process", connected=True,
                                   detail="digital twin")  # never changes

    @property
    def step_index(self) -> int:
        return self.sim.step_index

    @property
    def t_s(self) -> float:
        return float(self.sim.plant_state.t_s)

    def read(self) -> PlantReading:
        sim = self.sim
        state = sim.plant_state
        contact, tau_abc = observe(sim.scenario.plant, sim.robot, state, sim.events,
                                   sim.step_s, sim.rng)
        self._pending = (state, contact)
        return PlantReading(
            q_mm=state.q_mm, tau_abc_mN=tau_abc, t_s=state.t_s,
            truth=TwinTruth(contact.force_mN, contact.trocar_mm, contact.offset_mm,
                            contact.eye_rotation))

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)

    def set_stop(self, latched: bool) -> None:
        pass  # the twin has no latch of its own: the loop's hold is the stop

    def command(self, qdot_mm_s: np.ndarray) -> np.ndarray:
        if self._pending is None:
            raise RuntimeError("TwinPlant.command() needs a read() first in each step")
        state, contact = self._pending
        self._pending = None
        qdot = np.asarray(qdot_mm_s, dtype=float) if self.enabled else np.zeros(5)
        sim = self.sim
        next_state = advance(sim.scenario.plant, sim.robot, state, contact, qdot,
                             sim.step_s)
        sim.plant_state = next_state
        sim.step_index += 1
        return next_state.at_limit

    def health(self) -> PlantHealth:
        return self._health

    def close(self) -> None:
        pass
