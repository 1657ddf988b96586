"""`rcm-console serve` (also plain `rcm-console`): the live console.

Starts the control loop on the twin (or, with `--robot udp://HOST:P`, on a robot over
the network: server.robot.network_plant) in a child process of its own
(server.runtime.loop_process), the viser scene on an internal port and FastAPI under
uvicorn on HOST:PORT, prints the one URL to open and runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from controller.bounds import Bounds
from controller.params import STRATEGIES
from controller.scenario import ScenarioError, load_scenario
from server.cli.common import PERIOD_S, SERVER_PORT, fail, out_of_bounds
from server.robot.key import RobotKeyError, add_link_arguments, link_key_from_args

DEFAULT_PERIOD_S = 0.01
# Python hands the GIL between threads every 5 ms by default: too coarse for a 10 ms
# loop that shares the process with the web server and the scene updater.
GIL_SWITCH_INTERVAL_S = 0.001


def register(subparsers: argparse._SubParsersAction) -> None:
    serve = subparsers.add_parser(
        "serve", help="start the live console on the digital twin (the default command)")
    serve.add_argument("--scenario", default="phantom-master-slave",
                       help="built-in name or path to a .toml file "
                            "(default: phantom-master-slave)")
    serve.add_argument("--host", default="127.0.0.1",
                       help="address to listen on (default 127.0.0.1, this machine only; "
                            "any other address needs an operator token)")
    serve.add_argument("--allowed-host", dest="allowed_hosts", action="append", default=[],
                       metavar="NAME",
                       help="a host name (or address) browsers reach the console by, "
                            "besides 127.0.0.1, localhost, ::1 and --host; repeatable. A "
                            "request with any other Host gets 400 (against DNS rebinding)")
    serve.add_argument("--token", default=None, metavar="TOKEN",
                       help="operator token: with one, every change (parameters, master, "
                            "reset, recording, ...) needs it, as 'Authorization: Bearer "
                            "TOKEN' or entered in the panel; viewing and the emergency stop "
                            "stay open. Prefer the RCM_CONSOLE_TOKEN environment variable "
                            "(a command line is visible to other users of the machine)")
    serve.add_argument("--port", type=int, default=8000,
                       help="port to listen on (default 8000; 0 picks a free one)")
    serve.add_argument("--period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                       help="control loop period and twin step in s (default 0.01; the "
                            "paper's step is 0.1)")
    serve.add_argument("--strategy", choices=STRATEGIES, default=None,
                       help="override the scenario's strategy")
    serve.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE", help="override a scenario value, e.g. beta_mN=50")
    serve.add_argument("--spin", type=float, default=None, metavar="SECONDS",
                       help="the loop waits actively for this last part of each period, "
                            "since waking from a sleep can be late by up to a "
                            "millisecond (default 0.001: all of a 1 kHz period, a tenth "
                            "of a core at 0.01; 0 sleeps only)")
    serve.add_argument("--loop-cpu", default="auto", metavar="CPU|auto|none",
                       help="give the control loop's process this CPU alone, the console "
                            "the others (default auto: the last CPU, when there are two "
                            "or more; none: leave both to the scheduler)")
    serve.add_argument("--scene-rate", type=float, default=30.0, metavar="HZ",
                       help="3D scene update rate (default 30 Hz)")
    serve.add_argument("--robot", default=None, metavar="udp://HOST:P|tcp://HOST:P",
                       help="drive a robot over the network (docs/robot-protocol.md, e.g. "
                            "rcm-console fake-robot) instead of the twin; motion waits for "
                            "the robot and an operator reset; needs --robot-key-file "
                            "or RCM_ROBOT_KEY (or --insecure-robot-link)")
    serve.add_argument("--force-limit", type=float, default=None, metavar="MN",
                       help="the safety supervisor's hard limit on |tau| in mN (default: "
                            "the scenario's safety.force_limit_mN, else 1500); other "
                            "limits with --set safety.KEY=VALUE")
    serve.add_argument("--sessions-dir", type=Path, default=None, metavar="DIR",
                       help="where recordings go and replays come from (default: "
                            "$RCM_SESSIONS_DIR, else ~/.local/share/rcm-console/sessions)")
    add_link_arguments(serve)
    serve.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    problem = out_of_bounds(args, port=SERVER_PORT, period=PERIOD_S,
                            spin=Bounds("how long the loop spins before a deadline", "s",
                                        0.0, 1.0))
    if problem is not None:
        return fail(problem)
    try:
        loop_cpu = _loop_cpu(args.loop_cpu)
    except ValueError as exc:
        return fail(str(exc))
    if not 1.0 <= args.scene_rate <= 120.0:
        return fail(f"--scene-rate must be in [1, 120] Hz, got {args.scene_rate}")
    from controller.safety import SafetyConfigError, split_safety_overrides, with_safety_overrides
    try:
        overrides, safety = split_safety_overrides(list(args.overrides))
    except SafetyConfigError as exc:
        return fail(str(exc))
    if args.force_limit is not None:
        safety["force_limit_mN"] = args.force_limit
    if args.strategy:
        overrides.append(f"controller.strategy={args.strategy}")
    try:
        scenario = load_scenario(args.scenario, overrides)
        # The limits travel in the scenario, so recordings hold the ones in force.
        scenario = replace(scenario, raw=with_safety_overrides(scenario.raw, safety))
    except (ScenarioError, SafetyConfigError) as exc:
        return fail(str(exc))
    robot_address, robot_key, robot = None, None, None
    if args.robot is not None:
        from server.robot.network_plant import RobotLink, parse_robot_url, resolve
        try:
            robot_address = parse_robot_url(args.robot)
            resolve(robot_address)
        except ValueError as exc:
            return fail(str(exc))
        try:
            robot_key = link_key_from_args(args, os.environ)
        except RobotKeyError as exc:
            return fail(str(exc))
        robot = RobotLink(args.robot, robot_key, insecure=args.insecure_robot_link)
    from server.web.auth import TOKEN_ENV, TokenError, is_loopback_host, token_from_options
    try:
        token = token_from_options(args.token, os.environ)
    except TokenError as exc:
        return fail(str(exc))
    if token is None and not is_loopback_host(args.host):
        return fail(f"refusing to listen on {args.host} without an operator token: anyone "
                    f"who can reach it could move the robot; set {TOKEN_ENV} (or pass "
                    f"--token), or listen on 127.0.0.1")
    from server.web.guard import GuardPolicy, HostNameError, allowed_host_names
    from server.web.serving import (
        HTTP_PARSER,
        PROXY_HEADERS,
        bind_listening_socket,
        console_url,
    )
    try:
        guard = GuardPolicy(allowed_host_names(args.host, args.allowed_hosts))
    except HostNameError as exc:
        return fail(str(exc))
    try:
        sock = bind_listening_socket(args.host, args.port)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return fail(f"port {args.port} on {args.host} is already in use; stop the other "
                        f"server or choose another port with --port")
        return fail(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}")

    # Imported here so that `--help` and argument errors stay fast.
    import uvicorn

    from server.web.app import DEFAULT_SPIN_S, Console, create_app
    from server.web.auth import OperatorAccess
    from server.web.browser_messages import MAX_VISER_CLIENT_MESSAGE_BYTES

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    # uvicorn shuts down gracefully on SIGINT/SIGTERM and then re-raises the signal;
    # turn SIGTERM, like Ctrl-C, into an exception so that everything is stopped below.
    signal.signal(signal.SIGTERM, _raise_stop)
    console = Console(scenario, period_s=args.period, scene_rate_hz=args.scene_rate,
                      sessions_dir=args.sessions_dir, access=OperatorAccess(token),
                      robot=robot,
                      spin_s=DEFAULT_SPIN_S if args.spin is None else args.spin,
                      loop_cpu=loop_cpu)
    try:
        console.start()
    except RuntimeError as exc:
        console.stop()
        sock.close()
        return fail(str(exc))
    try:
        port = sock.getsockname()[1]
        print(f"rcm-console: {scenario.name}, loop period {args.period * 1000:g} ms; "
              f"open {console_url(args.host, port)}  (Ctrl-C stops)", flush=True)
        if token is not None:
            print("rcm-console: changes need the operator token; viewing and the "
                  "emergency stop are open to everyone", flush=True)
        if robot_address is not None:
            link = "authenticated link" if robot_key is not None else \
                "INSECURE link (version 1)"
            print(f"rcm-console: driving the robot at {robot_address} ({link}); motion "
                  f"stays held until it answers and an operator resets", flush=True)
        # Browsers send small messages only (server.web.auth): a larger one is refused by
        # the protocol layer before it is buffered.
        config = uvicorn.Config(create_app(console, guard=guard), log_level="warning",
                                timeout_graceful_shutdown=3, proxy_headers=PROXY_HEADERS,
                                http=HTTP_PARSER,
                                ws_max_size=MAX_VISER_CLIENT_MESSAGE_BYTES)
        uvicorn.Server(config).run(sockets=[sock])
    except (KeyboardInterrupt, _StopRequestedError):
        pass  # the normal way to stop a server
    finally:
        console.stop()
        sock.close()
    print("rcm-console: stopped", flush=True)
    return 0


def _loop_cpu(text: str) -> int | None:
    """--loop-cpu: a CPU this process may use, "auto" or "none"."""
    from server.runtime.cpus import allowed_cpus, dedicated_cpu

    if text == "auto":
        return dedicated_cpu()
    if text == "none":
        return None
    allowed = sorted(allowed_cpus())
    if not text.isdigit() or int(text) not in allowed:
        raise ValueError(f"--loop-cpu must be auto, none or one of the CPUs this process "
                         f"may use ({', '.join(map(str, allowed)) or 'none here'}), "
                         f"got {text!r}")
    return int(text)


class _StopRequestedError(Exception):
    """SIGTERM received."""


def _raise_stop(signum: int, frame: object) -> None:
    raise _StopRequestedError
