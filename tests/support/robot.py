"""A console loop and the fake robot over the network, stepped by hand (`Rig`), or the
loop on its thread and the robot stepped by the test in real time (`PacedRig`)."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.requests import EStopReset, SetMaster
from controller.safety import SafetyLimits
from controller.scenario import Scenario, build_scenario, load_scenario
from controller.simulation import Sample, Simulation
from server.robot.fake_robot import FakeRobot
from server.robot.link_timing import LinkTiming
from server.robot.network_plant import NetworkPlant
from server.runtime.loop import ControlLoop
from sessions.reader import load_session
from sessions.recording import Recorder, session_metadata

PERIOD_S = 0.01


STALE = 3  # the default bound, in periods: motion is held from then on


KEY = b"the fault tests' robot link key"  # both sides' pre-shared key


class Clock:
    """A monotonic clock the test advances (s)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def live(scenario: Scenario, period_s: float = PERIOD_S) -> Scenario:
    raw = copy.deepcopy(scenario.raw)
    raw.setdefault("run", {})["step_s"] = period_s
    raw["events"] = []
    return build_scenario(raw)


class Rig:
    """A fake robot, the console's loop on a network plant talking to it, a recorder."""

    def __init__(self, path: Path, transport: str, overrides: tuple[str, ...] = (), *,
                 key: bytes | None = KEY, robot_key: bytes | None = KEY) -> None:
        self.clock = Clock()
        self.robot_key = robot_key
        self.scenario = live(load_scenario("phantom-master-slave", list(overrides)))
        self.transport = transport
        self.robot = self._new_robot(0)
        sim = Simulation.from_scenario(self.scenario)
        self.plant = NetworkPlant(self.robot.url, PERIOD_S, sim.robot.joint_lower_mm,
                                  sim.robot.joint_upper_mm,
                                  SafetyLimits.from_scenario_raw(self.scenario.raw),
                                  key=key, clock=self.clock)
        self.loop = ControlLoop(sim, plant=self.plant)
        self.path = path
        self.recorder = Recorder(path, session_metadata(self.scenario, sim.params, sim.seed,
                                                        source="robot"))
        self.loop.add_sink(self.recorder)
        self.loop.add_event_listener(self.recorder.event)
        self.events: list[tuple[str, int, dict[str, Any]]] = []
        self.loop.add_event_listener(lambda kind, step, t_s, data:
                                     self.events.append((kind, step, data)))
        self.robot_alive = True

    def _new_robot(self, port: int) -> FakeRobot:
        return FakeRobot(self.scenario, port, transport=self.transport, period_s=PERIOD_S,
                         clock=self.clock, seed=3, key=self.robot_key)

    def period(self) -> Sample | None:
        """One robot period, then one console period; the clock moves on by one.

        Loopback delivery is quick but not instant: before each side's step, wait for
        the packet the other side has just sent, so that every run counts the same.
        """
        if self.robot_alive:
            before = self.robot.last_clean_state
            self.robot.tick()
            state = self.robot.last_clean_state
            if state != before:
                arrive(lambda: self.plant.newest_state_sequence == state, self.plant.poll,
                       self.plant.wait_for_data)
        sample = self.loop.tick()
        command = self.plant.last_command_sent
        if self.robot_alive and command is not None:
            self.robot.poll()  # (over TCP this accepts a new connection)
            if self.robot.has_console:
                arrive(lambda: self.robot.newest_command_sequence == command,
                       self.robot.poll, self.robot.wait_for_data)
        self.clock.now += PERIOD_S
        return sample

    def periods(self, n: int) -> list[Sample]:
        return [s for s in (self.period() for _ in range(n)) if s is not None]

    def reset(self) -> dict[str, Any]:
        future = self.loop.request(EStopReset())
        self.period()
        return future.result(timeout=0)

    def start_moving(self) -> list[Sample]:
        """Connect, reset, and move the master until the joints follow."""
        for _ in range(50):
            self.period()
            if self.plant.connected and self.loop.safety_state["plant"]["connected"]:
                break
        self.periods(3)  # acks of our commands come back: the readings are fresh
        self.reset()
        master = self.loop.request(SetMaster(0.05, 0.0, 0.1))
        moving = self.periods(10)
        master.result(timeout=0)
        assert all(np.any(s.qdot_cmd_mm_s != 0.0) for s in moving[1:])
        return moving

    def trips(self) -> list[tuple[int, str, dict[str, Any]]]:
        return [(step, data["reason"], data) for kind, step, data in self.events
                if kind == "safety-trip"]

    def restart_robot(self) -> None:
        self.robot = self._new_robot(self.plant.address.port)
        self.robot_alive = True

    def kill_robot(self) -> None:
        self.robot.close()
        self.robot_alive = False

    def close(self) -> list[dict[str, Any]]:
        """Stop everything; the recorded events."""
        self.loop.stop()
        if self.robot_alive:
            self.robot.close()
        self.recorder.close()
        return load_session(self.path).events


class PacedRig:
    """The console's loop on its own thread (real time, no spin) driving a fake robot
    over UDP that the test steps by hand (`robot.tick()`), both paired under KEY, the
    loop at period_s, the robot saying it steps at robot_period_s (default the same);
    each side takes the other for gone after two periods of silence. The robot's
    `timing` (a LinkTiming) measures the answers."""

    def __init__(self, period_s: float, robot_period_s: float | None = None) -> None:
        self.period_s = period_s
        self.scenario = live(load_scenario("phantom-master-slave"), period_s)
        self.robot = FakeRobot(self.scenario, transport="udp", key=KEY,
                               period_s=robot_period_s or period_s,
                               peer_timeout_s=2 * period_s)
        self.timing = self.robot.timing = LinkTiming()
        sim = Simulation.from_scenario(self.scenario)
        limits = replace(SafetyLimits.from_scenario_raw(self.scenario.raw),
                         disconnect_timeout_s=2 * period_s)
        self.plant = NetworkPlant(self.robot.url, period_s, sim.robot.joint_lower_mm,
                                  sim.robot.joint_upper_mm, limits, key=KEY)
        self.loop = ControlLoop(sim, plant=self.plant, limits=limits)
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.loop.add_event_listener(lambda kind, step, t_s, data:
                                     self.events.append((kind, data)))
        self.loop.start()

    def listen(self, duration_s: float) -> None:
        """Take in what the console sends for duration_s, as it arrives (as
        `FakeRobot.run` does between its ticks)."""
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            if self.robot.wait_for_data(left):
                self.robot.poll()

    def connect(self, timeout_s: float = 10.0) -> None:
        """Step the robot every period until the console has paired with it and heard
        its period."""
        deadline = time.monotonic() + timeout_s
        while not (self.plant.connected and self.plant.robot_period_s is not None):
            assert time.monotonic() < deadline, "the console never paired with the robot"
            self.robot.tick()
            self.listen(self.period_s)

    def close(self) -> None:
        self.loop.stop()
        self.robot.close()


def arrive(arrived: Callable[[], bool], take_in: Callable[[], Any],
           wait: Callable[[float], bool], timeout_s: float = 5.0) -> None:
    """Wait (on the socket, not a clock) until a packet sent over the loopback is in."""
    deadline = time.monotonic() + timeout_s
    take_in()
    while not arrived():
        assert time.monotonic() < deadline, "a packet sent over the loopback never came"
        wait(0.05)
        take_in()
