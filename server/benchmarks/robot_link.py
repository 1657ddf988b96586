"""The robot link at 1 kHz, as `rcm-console bench --robot-link` measures it.

`robot_link` starts the reference driver (`server.robot.fake_robot.FakeRobot`, with a
`LinkTiming`) in a process of its own and the console as `rcm-console serve --robot URL`
runs it (its loop in a child process, on a CPU of its own when there are two or more;
the scene publisher running), pairs them under a fresh key, resets and plays
phantom-sweep's sweep preset, and returns what the robot measured over `seconds`: the
time from each STATE's send to the arrival of the command computed from it (the
COMMAND's ack). Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import secrets
import tempfile
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection

from controller.requests import EStopReset, PlayPreset
from controller.scenario import load_scenario
from server.robot.fake_robot import FakeRobot, parse_fault
from server.robot.link_timing import LinkLatency, LinkTiming
from server.robot.network_plant import TRANSPORTS, RobotLink
from server.runtime.cpus import allowed_cpus, dedicated_cpu, pin_process, raise_priority
from server.runtime.loop_process import LoopProcess

LINK_PERIOD_S = 0.001
LINK_SCENARIO = "phantom-sweep"
# How long the robot's process may take to start, and the link to pair and move (s).
START_TIMEOUT_S = 60.0
# After the measurement, how long answers to its last states may still arrive (s),
# besides a delay fault's delay.
ANSWER_GRACE_S = 0.2
# Before the measurement, how long the link runs in motion (s): pairing, the reset and
# the preset's first commands are not the steady state.
SETTLE_S = 0.5


def _robot(transport: str, key: bytes, faults: Sequence[str], cpus: set[int],
           control: Connection) -> None:
    """The robot's process: serve the twin until told "close"; "start" (with the faults
    injected then) and "stop" the measurement, "summary" sends the LinkLatency back."""
    if cpus:
        pin_process(cpus)  # off the loop's CPU, like the console's other processes
    # A robot's controller runs at real-time priority on hardware of its own; here it
    # shares a CPU with the console's web process (docs/modules.md, the robot link).
    raise_priority(fifo=True)
    timing = LinkTiming()
    robot = FakeRobot(load_scenario(LINK_SCENARIO), 0, transport=transport,
                      period_s=LINK_PERIOD_S, key=key, timing=timing)
    robot.start()
    try:
        control.send(robot.url)
        while (message := control.recv()) != "close":
            if message == "start":
                for event in map(parse_fault, faults):
                    robot.inject(event.kind, event.value)
                timing.start()
            elif message == "stop":
                timing.stop()
            elif message == "summary":
                control.send(timing.summary(robot.period_s))
    finally:
        robot.close()


def _wait(condition: Callable[[], bool], what: str, timeout_s: float = START_TIMEOUT_S
          ) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench: no {what} within {timeout_s:g} s")
        time.sleep(0.05)


def _measure(loop: LoopProcess, control: Connection, seconds: float, grace_s: float,
             progress: Callable[[float], None] | None) -> LinkLatency:
    """Once the console's `loop` is linked: reset, play the sweep, settle, and have the
    robot measure for `seconds`; its LinkLatency."""
    _wait(lambda: loop.safety_state["plant"]["connected"], "robot connected")

    def moving() -> bool:
        # Refused while a trip's cause persists (a loaded machine can starve the robot
        # for half a second): try again.
        if not loop.safety_state["motion_enabled"]:
            loop.request(EStopReset()).exception(timeout=5)
        return loop.request(PlayPreset("sweep")).exception(timeout=5) is None

    _wait(moving, "reset and preset accepted")
    time.sleep(SETTLE_S)
    control.send("start")
    end = time.monotonic() + seconds
    while (now := time.monotonic()) < end:
        time.sleep(min(0.5, end - now))
        if progress is not None:
            progress(1.0 - (end - time.monotonic()) / seconds)
        if loop.status.preset is None and loop.safety_state["motion_enabled"]:
            loop.request(PlayPreset("sweep"))
    control.send("stop")
    time.sleep(grace_s)
    control.send("summary")
    if not control.poll(10.0):
        raise RuntimeError("bench: the fake robot did not report")
    return control.recv()


def robot_link(transport: str, seconds: float, faults: Sequence[str] = (),
               progress: Callable[[float], None] | None = None) -> LinkLatency:
    """The link over `transport` (udp or tcp) for `seconds`, measured by the robot;
    faults: the fake robot's `--fault` specs as KIND[=VALUE], injected as the
    measurement starts (after the link pairs and moves). ValueError for a bad one."""
    from server.web.app import Console

    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {TRANSPORTS}, got {transport!r}")
    events = [parse_fault(text) for text in faults]
    if any(event.start_s or event.duration_s is not None for event in events):
        raise ValueError(f"faults {list(faults)}: the bench injects each for the whole "
                         f"measurement; give KIND[=VALUE] only")
    # The answers to the last states sent come a delay fault later.
    grace_s = ANSWER_GRACE_S + sum(e.value for e in events if e.kind == "delay")
    key = secrets.token_bytes(32)
    loop_cpu = dedicated_cpu()
    allowed = allowed_cpus()
    spawn = multiprocessing.get_context("spawn")
    ours, theirs = spawn.Pipe()
    robot = spawn.Process(target=_robot, daemon=True,
                          args=(transport, key, tuple(faults),
                                allowed - {loop_cpu} if loop_cpu is not None else set(),
                                theirs))
    robot.start()
    try:
        _wait(lambda: ours.poll() or robot.exitcode is not None, "fake robot started")
        if robot.exitcode is not None:
            raise RuntimeError("bench: the fake robot's process exited at its start")
        url = ours.recv()
        with tempfile.TemporaryDirectory() as folder:
            console = Console(load_scenario(LINK_SCENARIO), period_s=LINK_PERIOD_S,
                              sessions_dir=folder, robot=RobotLink(url, key),
                              loop_cpu=loop_cpu)
            try:
                console.start()
                return _measure(console.loop, ours, seconds, grace_s, progress)
            finally:
                console.stop()
    finally:
        if allowed:
            pin_process(allowed)  # the console kept the loop's CPU for itself
        with contextlib.suppress(OSError):  # the robot's process has gone already
            ours.send("close")
        robot.join(10)
        if robot.exitcode is None:
            robot.terminate()
            robot.join(5)
