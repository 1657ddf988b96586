"""The robot link's attacks, each reproduced and refused (protocol version 2), and the
happy path with a shared key: motion, the e-stop acknowledged by the driver's own latch,
the driver's watchdog on link loss.

Console and fake robot run tick by tick on the test's clock over real loopback sockets
(`Rig` of tests/test_server/test_robot_faults.py); an attacker is a process of its own sending real
datagrams, or, for a forged source address (which a test cannot send), bytes handed to
the console's packet intake as if they had come from the robot's address.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support import polling
from support.robot import KEY, PERIOD_S, STALE, Rig

from controller.requests import EStop, EStopReset, SetMaster
from controller.scenario import load_scenario
from server.robot import protocol as rp
from server.robot.fake_robot import FakeRobot
from server.robot.network_plant import NetworkPlant, RobotLink
from server.web.app import Console

ROOT = Path(__file__).resolve().parents[2]
wait_for = polling.waiter(20.0)

# A third party on the robot's network: sends what it can make for `seconds`, then
# prints what came back. Without the key it can only forge; with it (an insider, or a
# second console) it tries to pair and, if welcomed, to command under the link key.
ATTACKER = r"""
import os, secrets, socket, sys, time
from server.robot import protocol as rp
port, seconds, key = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3].encode()
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.connect(("127.0.0.1", port))
sock.setblocking(False)
session, sequence, link, welcomed = secrets.randbits(32), 0, None, 0
nonce = secrets.token_bytes(rp.NONCE_BYTES)
fast = (3.0, 0.0, 3.0, 0.0, 0.0)  # mm/s, q1 and q3, as in the report
deadline = time.monotonic() + seconds
while time.monotonic() < deadline:
    sequence += 1
    command = rp.Command(session, sequence, 0, rp.COMMAND_ENABLE | rp.COMMAND_RELEASE, fast)
    packets = [rp.encode(command),                                   # version 1, CRC
               rp.encode(command, b"a guessed key of 16+ bytes")]    # version 2, no key
    if key:
        packets.append(rp.encode(rp.Hello(session, sequence, nonce), key))
    if link is not None:
        packets.append(rp.encode(command, link))
    for data in packets:
        try:
            sock.send(data)
        except OSError:
            pass
    try:
        welcome = rp.decode(sock.recv(512), rp.LinkKeys(key or b"-"))
        if isinstance(welcome, rp.Welcome):
            link, welcomed = rp.link_key(key, nonce, welcome.robot_nonce), welcomed + 1
    except (BlockingIOError, OSError, rp.PacketError):
        pass
    time.sleep(0.002)
print(f"sent {sequence} welcomed {welcomed}", flush=True)
"""


def attack(port: int, seconds: float, key: bytes = b"") -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", ATTACKER, str(port), str(seconds),
                             key.decode()], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def run_while(rig: Rig, process: subprocess.Popen[str]) -> str:
    """Step console and robot until the attacker is done; its report."""
    for _ in range(100_000):
        if process.poll() is not None:
            break
        rig.period()
    out, _ = process.communicate(timeout=30)
    return out


def robot_q(rig: Rig) -> np.ndarray:
    return rig.robot.sim.plant_state.q_mm.copy()


def shown(rig: Rig) -> str:
    """What every viewer sees of the loop (/api/state, the stream, the panel)."""
    return json.dumps(rig.loop.state_dict())


@pytest.fixture
def udp_rig(tmp_path: Path) -> Iterator[Rig]:
    rig = Rig(tmp_path / "link.mcap", "udp")
    yield rig
    if not rig.recorder.closed:
        rig.close()


# ---- the attacks -------------------------------------------------------------------

@pytest.mark.parametrize("with_key", [False, True], ids=["no-key", "insider-with-key"])
def test_a_third_party_process_cannot_command_the_driver(udp_rig: Rig,
                                                         with_key: bool) -> None:
    rig = udp_rig
    rig.start_moving()
    rig.loop.request(EStop())
    rig.periods(5)
    still = robot_q(rig)
    attacker = attack(rig.robot.port, 1.0, KEY if with_key else b"")
    report = run_while(rig, attacker)
    assert report.startswith("sent ") and int(report.split()[1]) > 10, report
    np.testing.assert_array_equal(robot_q(rig), still)  # not a micrometre
    assert rig.robot.stop_latched and not rig.robot.moving
    rejected = rig.robot.rejected
    assert rejected["version"] > 0 and rejected["authentication"] > 0
    if with_key:  # the key alone does not take the robot from its living console
        assert rejected["busy"] > 0 and report.endswith("welcomed 0\n"), report
    assert rig.robot.pairings == 1 and rig.plant.connected
    assert rig.loop.safety_state["plant"]["robot_stop_latched"]


def test_a_forged_state_with_a_valid_crc_but_no_key_is_refused(udp_rig: Rig) -> None:
    rig = udp_rig
    rig.start_moving()
    assert str(rig.robot.session) not in shown(rig)  # nothing to copy the session from
    assert "robot_session" not in rig.loop.safety_state["plant"]
    robot = rig.robot
    fake = rp.State(robot.session, robot._sequence + 50, 0, 0, rp.STATE_ENABLED,
                    (5.0, 0.0, 5.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    forged = [rp.encode(fake),                             # version 1: a valid CRC
              rp.encode(fake, b"not the robot's link key")]  # version 2: a made-up tag
    for _ in range(30):  # the spoofer's packets arrive from the robot's address
        for data in forged:
            rig.plant._take(data, rig.clock())
        sample = rig.period()
        assert sample is not None and np.abs(sample.q_mm - fake.q_mm).max() > 1.0
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    assert rejected["version"] == 30 and rejected["authentication"] == 30
    assert rejected["out-of-order"] == 0  # the real packets are still taken
    assert rig.loop.supervisor.motion_allowed and rig.plant.connected


def test_a_sequence_jump_beyond_the_window_is_refused_even_without_a_key(
        tmp_path: Path) -> None:
    rig = Rig(tmp_path / "insecure.mcap", "udp", key=None, robot_key=None)
    rig.start_moving()
    robot = rig.robot
    ahead = rp.State(robot.session, robot._sequence + rp.SEQUENCE_WINDOW + 10, 0, 0,
                     rp.STATE_ENABLED, (5.0, 0.0, 5.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    rig.plant._take(rp.encode(ahead), rig.clock())
    moving = rig.periods(20)
    assert all(np.abs(s.q_mm - ahead.q_mm).max() > 1.0 for s in moving)
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    assert rejected["out-of-window"] == 1 and rejected["out-of-order"] == 0
    assert rig.loop.supervisor.motion_allowed
    assert rig.loop.safety_state["plant"]["authenticated"] is False
    rig.close()


def test_heartbeats_alone_do_not_keep_the_link_connected(udp_rig: Rig) -> None:
    rig = udp_rig
    rig.start_moving()
    rig.robot.inject("loss", 1.0)  # every STATE lost; the heartbeats still arrive
    received = rig.plant.received
    rig.periods(int(0.7 / PERIOD_S))
    assert rig.plant.received > received  # heartbeats came in ...
    assert not rig.plant.connected  # ... and did not count
    assert "disconnected" in rig.loop.status.tripped


def capture(rig: Rig) -> tuple[list[bytes], list[bytes]]:
    """From now on, keep every datagram the console receives and sends."""
    received: list[bytes] = []
    sent: list[bytes] = []
    link = rig.plant.link
    receive, send = link.receive, link.send

    def receiving() -> list[bytes]:
        packets = receive()
        received.extend(packets)
        return packets

    def sending(data: bytes) -> bool:
        sent.append(data)
        return send(data)

    link.receive, link.send = receiving, sending  # type: ignore[method-assign]
    return received, sent


def kinds(packets: list[bytes], kind: int) -> list[bytes]:
    return [p for p in packets if p[3] == kind]


def test_replayed_packets_and_handshakes_are_refused(udp_rig: Rig) -> None:
    rig = udp_rig
    received, sent = capture(rig)
    rig.start_moving()
    hello, welcome = kinds(sent, rp.HELLO)[-1], kinds(received, rp.WELCOME)[-1]
    old_states, old_commands = kinds(received, rp.STATE), kinds(sent, rp.COMMAND)
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    before = dict(rejected)

    # Within the pairing: a replayed STATE is a duplicate, a replayed WELCOME stale.
    for data in (old_states[-1], old_states[0], welcome):
        rig.plant._take(data, rig.clock())
    rig.periods(5)
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    assert rejected["out-of-order"] - before["out-of-order"] == 3
    assert rig.plant.pairings == 1

    # A replayed HELLO from another address while the console is alive: refused.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as replayer:
        replayer.settimeout(0.2)
        replayer.sendto(hello, ("127.0.0.1", rig.robot.port))
        rig.periods(3)
        assert rig.robot.rejected["busy"] == 1
        with pytest.raises(TimeoutError):
            replayer.recv(512)
    assert rig.robot.pairings == 1 and rig.loop.supervisor.motion_allowed

    # The console restarts: once the robot has held long enough, a new one pairs, and
    # the packets of the old pairing, replayed from the new console's address, fail.
    for _ in range(int(0.6 / PERIOD_S)):
        rig.robot.tick()
        rig.clock.now += PERIOD_S
    console = NetworkPlant(rig.robot.url, PERIOD_S, rig.loop.robot.joint_lower_mm,
                           rig.loop.robot.joint_upper_mm, key=KEY, clock=rig.clock)
    try:
        for _ in range(50):
            console.read()
            console.command(np.zeros(5))
            rig.robot.tick()
            rig.clock.now += PERIOD_S
            if console.connected:
                break
        assert console.connected and rig.robot.pairings == 2
        q = robot_q(rig)
        for data in old_commands:
            console.link.sock.send(data)
        for data in old_states:
            console._take(data, rig.clock())
        for _ in range(5):
            console.read()
            console.command(np.zeros(5))
            rig.robot.tick()
            rig.clock.now += PERIOD_S
        assert rig.robot.rejected["authentication"] == len(old_commands) > 10
        assert console.rejected["authentication"] == len(old_states) > 10
        assert not rig.robot.moving
        np.testing.assert_array_equal(robot_q(rig), q)
    finally:
        console.close()


def test_a_replayed_hello_of_an_earlier_pairing_does_not_keep_a_console_out(
        udp_rig: Rig) -> None:
    """The attack: once the robot was idle, a process without the key replayed a HELLO
    it had recorded, once per period; the driver paired with each replay, so that the
    new console's link key never held: it never connected (3 s, 300 periods)."""
    rig = udp_rig
    _, sent = capture(rig)
    rig.start_moving()
    hello = kinds(sent, rp.HELLO)[-1]
    for _ in range(int(0.6 / PERIOD_S)):  # the first console goes silent: the driver
        # holds, then forgets it
        rig.robot.tick()
        rig.clock.now += PERIOD_S
    console = NetworkPlant(rig.robot.url, PERIOD_S, rig.loop.robot.joint_lower_mm,
                           rig.loop.robot.joint_upper_mm, key=KEY, clock=rig.clock)
    replayed = 0
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as replayer:
            for _ in range(100):
                console.read()
                console.command(np.zeros(5))
                replayer.sendto(hello, ("127.0.0.1", rig.robot.port))
                replayed += 1
                rig.robot.wait_for_data(0.05)
                rig.robot.tick()
                rig.clock.now += PERIOD_S
                if console.connected:
                    break
        assert console.connected and rig.robot.pairings == 2
        # Refused as a replay while the new pairing was pending, as busy once it held.
        assert rig.robot.rejected["out-of-order"] >= 1
        assert rig.robot.rejected["out-of-order"] + rig.robot.rejected["busy"] == replayed
    finally:
        console.close()


def test_a_wrong_key_never_connects_and_never_moves(tmp_path: Path) -> None:
    rig = Rig(tmp_path / "wrong.mcap", "udp", robot_key=b"another key, 16+ bytes long")
    q = robot_q(rig)
    rig.periods(100)
    assert not rig.plant.connected and rig.plant.pairings == 0
    assert rig.robot.rejected["authentication"] > 0 and rig.robot.pairings == 0
    refused = rig.loop.request(EStopReset())
    rig.period()
    assert refused.exception() is not None
    np.testing.assert_array_equal(robot_q(rig), q)
    rig.close()


def test_a_console_without_a_key_cannot_drive_a_robot_with_one(tmp_path: Path) -> None:
    rig = Rig(tmp_path / "v1.mcap", "udp", key=None)
    rig.periods(60)
    assert not rig.plant.connected and rig.robot.rejected["version"] > 0
    assert rig.robot.newest_command_sequence is None
    rig.close()


# ---- the happy path ----------------------------------------------------------------

def test_shared_key_motion_estop_acknowledged_by_the_robots_latch(udp_rig: Rig) -> None:
    rig = udp_rig
    moving = rig.start_moving()
    assert rig.robot.moving and np.any(moving[-1].q_mm != moving[0].q_mm)
    health = rig.loop.safety_state["plant"]
    assert health["authenticated"] and health["robot_stop_latched"] is False
    rig.loop.request(EStop())
    rig.periods(3)
    assert rig.robot.stop_latched and not rig.robot.moving
    health = rig.loop.safety_state["plant"]
    assert health["robot_stop_latched"] and "acknowledged by the robot" in health["detail"]
    q = robot_q(rig)
    rig.periods(10)
    np.testing.assert_array_equal(robot_q(rig), q)  # the robot's latch holds it
    rig.reset()  # the operator's reset releases the robot's latch too
    master = rig.loop.request(SetMaster(0.05, 0.0, 0.1))
    rig.periods(5)
    master.result(timeout=0)
    assert not rig.robot.stop_latched and rig.robot.moving
    assert rig.loop.safety_state["plant"]["robot_stop_latched"] is False


def test_the_robots_watchdog_stops_it_when_the_console_goes_silent(udp_rig: Rig) -> None:
    rig = udp_rig
    rig.start_moving()
    assert rig.robot.moving
    ticks = 0
    while rig.robot.moving:  # the console is gone: the robot ticks alone
        rig.robot.tick()
        rig.clock.now += PERIOD_S
        ticks += 1
        assert ticks <= STALE + 1
    assert ticks == STALE + 1  # the command is stale after command_timeout_periods
    q = robot_q(rig)
    for _ in range(int(0.6 / PERIOD_S)):
        rig.robot.tick()
        rig.clock.now += PERIOD_S
    np.testing.assert_array_equal(robot_q(rig), q)
    # Silent for longer than peer_timeout_s: a new console may pair now.
    assert not rig.robot.console_alive(rig.clock())


def test_the_driver_refuses_a_command_above_its_own_speed_limit(udp_rig: Rig) -> None:
    rig = udp_rig
    rig.start_moving()
    robot = rig.robot
    fast = rp.Command(rig.plant.session, rig.plant._sequence + 1, 0, rp.COMMAND_ENABLE,
                      (robot.max_joint_speed_mm_s + 1.0, 0.0, 0.0, 0.0, 0.0))
    rig.plant._sequence += 1
    rig.plant.link.send(rp.encode(fast, rig.plant._keys.link))
    robot.poll()
    q = robot_q(rig)
    robot.tick()
    assert robot.rejected["over-speed"] == 1 and not robot.moving
    np.testing.assert_array_equal(robot_q(rig), q)  # held, not slowed down

    with pytest.raises(ValueError, match="joint-speed limit"):
        FakeRobot(rig.scenario, max_joint_speed_mm_s=0.0)


# ---- the console -------------------------------------------------------------------

def test_the_panel_says_whether_the_robot_acknowledged_the_estop(tmp_path: Path) -> None:
    scenario = load_scenario("phantom-master-slave")
    robot = FakeRobot(scenario, key=KEY)
    robot.start()
    console = Console(scenario, sessions_dir=tmp_path, robot=RobotLink(robot.url, KEY))
    try:
        console.start()
        wait_for(lambda: console.loop.safety_state["plant"]["connected"], what="the robot")
        assert "stop latch" not in console.scene.panel.status_md.content
        console.loop.request(EStop()).result(timeout=10)
        wait_for(lambda: "the robot's own stop latch: **acknowledged**" in
                 console.scene.panel.status_md.content, what="the panel's acknowledgement")
        assert robot.stop_latched
    finally:
        console.stop()
        robot.close()


def test_a_console_refuses_to_drive_a_robot_without_a_key_unless_told() -> None:
    with pytest.raises(ValueError, match="needs a key"):
        RobotLink("udp://127.0.0.1:9")
    assert RobotLink("udp://127.0.0.1:9", insecure=True).kind == "udp"
