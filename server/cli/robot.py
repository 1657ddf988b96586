"""`rcm-console fake-robot`: the digital twin served behind the robot protocol.

    rcm-console fake-robot --port 9000 --robot-key-file KEY [--transport udp|tcp]
                           [--scenario NAME] [--set KEY=VALUE ...] [--period S]
                           [--max-joint-speed MM_S] [--fault SPEC ...]

Then `rcm-console serve --robot udp://127.0.0.1:9000 --robot-key-file KEY` drives it
over real sockets (the key: server.robot.key; or RCM_ROBOT_KEY on both sides).
Faults (server.robot.fake_robot) are scheduled relative to motion start, the first
enabled command: `--fault spike=2000@1+0.2` adds 2000 mN for 0.2 s one second in.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import threading

from controller.bounds import Bounds
from controller.scenario import ScenarioError, load_scenario
from server.cli.common import PERIOD_S, fail, out_of_bounds
from server.robot.key import RobotKeyError, add_link_arguments, link_key_from_args
from server.runtime.cpus import raise_priority

DEFAULT_PERIOD_S = 0.01


# The robot's port: the console connects to it, so it cannot be "any free one".
ROBOT_PORT = Bounds("the port the robot listens on", "", 1, 65535)


def register(subparsers: argparse._SubParsersAction) -> None:
    robot = subparsers.add_parser(
        "fake-robot", help="serve the digital twin behind the robot protocol "
                           "(docs/robot-protocol.md), with fault injection")
    robot.add_argument("--port", type=int, required=True, help="port to listen on")
    robot.add_argument("--host", default="127.0.0.1", help="address to listen on")
    robot.add_argument("--transport", choices=("udp", "tcp"), default="udp",
                       help="udp (default) or tcp")
    robot.add_argument("--scenario", default="phantom-master-slave",
                       help="built-in name or path to a .toml file "
                            "(default: phantom-master-slave)")
    robot.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE",
                       help="override a scenario value, e.g. eye.slip_force_mN=3000")
    robot.add_argument("--period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                       help="the robot's control period in s (default 0.01; use the "
                            "console's --period)")
    robot.add_argument("--fault", dest="faults", action="append", default=[],
                       metavar="KIND[=VALUE][@START_S][+DURATION_S]",
                       help="inject a fault, START_S after motion starts: loss=P, "
                            "delay=S, garbage=P, nan-force, spike=MN, silent, "
                            "robot-fault, eye-rotation=RAD (repeatable)")
    robot.add_argument("--seed", type=int, default=0,
                       help="seed of the fault injection's randomness (loss, garbage)")
    robot.add_argument("--max-joint-speed", type=float, default=None, metavar="MM_S",
                       help="refuse (hold for) any command with a joint faster than this "
                            "(default 25 mm/s, above the console's own clamp)")
    add_link_arguments(robot)
    robot.set_defaults(handler=_fake_robot)


def _fake_robot(args: argparse.Namespace) -> int:
    from server.robot.fake_robot import DEFAULT_MAX_JOINT_SPEED_MM_S, FakeRobot, parse_fault

    problem = out_of_bounds(args, port=ROBOT_PORT, period=PERIOD_S)
    if problem is not None:
        return fail(problem)
    try:
        scenario = load_scenario(args.scenario, args.overrides)
    except ScenarioError as exc:
        return fail(str(exc))
    try:
        schedule = tuple(parse_fault(text) for text in args.faults)
    except ValueError as exc:
        return fail(str(exc))
    speed = DEFAULT_MAX_JOINT_SPEED_MM_S if args.max_joint_speed is None \
        else args.max_joint_speed
    if not 0 < speed < float("inf"):
        return fail(f"--max-joint-speed must be a positive number of mm/s, got {speed}")
    try:
        key = link_key_from_args(args, os.environ)
    except RobotKeyError as exc:
        return fail(str(exc))
    try:
        robot = FakeRobot(scenario, args.port, host=args.host, transport=args.transport,
                          period_s=args.period, schedule=schedule, seed=args.seed,
                          key=key, max_joint_speed_mm_s=speed)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return fail(f"{args.transport} port {args.port} on {args.host} is already in "
                        f"use; stop the other robot or choose another --port")
        return fail(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}")

    stop = threading.Event()

    def request_stop(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    faults = f", faults: {', '.join(args.faults)}" if args.faults else ""
    link = "authenticated link" if key is not None else "INSECURE link (version 1)"
    print(f"fake-robot: {scenario.name} twin on {robot.url}, {link}, period "
          f"{args.period * 1000:g} ms{faults}  (Ctrl-C stops)", flush=True)
    # It plays a robot's controller, whose loop a real robot runs at real-time priority:
    # at nice 0 on a busy machine it went silent for a quarter of a second, and the
    # console rightly tripped stale-sensor on a run without faults.
    raise_priority(fifo=True)
    try:
        robot.run(stop)
    finally:
        robot.close()
    print("fake-robot: stopped", flush=True)
    return 0
