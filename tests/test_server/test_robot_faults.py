"""Fault injection through the fake robot, over real loopback sockets (UDP and TCP).

Console loop and fake robot are stepped tick by tick, alternately, on one clock that
the test advances one period per tick, so that every bound is counted in periods,
exactly: each test injects one fault mid-motion and asserts that commanded motion stops
within its bound, that the loop keeps serving its state, and that the recording holds
the trip. Packets travel through the kernel; only the clock is the test's.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from support.robot import PERIOD_S, STALE, Rig

from controller.requests import EStopReset, SetMaster
from controller.safety import SafetyLimits
from controller.simulation import Sample
from server.robot import protocol as rp
from sessions.reader import load_session

# ... and the stale-sensor trip latches once the data is this many periods old.
STALE_TRIP = round(SafetyLimits().max_stale_s / PERIOD_S)


@pytest.fixture(params=["udp", "tcp"])
def rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    rig = Rig(tmp_path / "robot.mcap", request.param)
    yield rig
    if not rig.recorder.closed:
        rig.close()


def periods_until_still(rig: Rig, limit: int = 50) -> tuple[int, list[Sample]]:
    """Run until a sample commands zero; (how many periods that took, the samples)."""
    samples: list[Sample] = []
    for n in range(1, limit + 1):
        sample = rig.period()
        assert sample is not None
        samples.append(sample)
        if np.all(sample.qdot_cmd_mm_s == 0.0):
            return n, samples
    raise AssertionError(f"motion did not stop within {limit} periods")


def periods_until_tripped(rig: Rig, reason: str, limit: int = 100) -> int:
    """Run until `reason` is latched; how many periods that took (0: it already was)."""
    for n in range(limit + 1):
        if reason in rig.loop.status.tripped:
            return n
        rig.period()
    raise AssertionError(f"{reason} did not trip within {limit} periods")


def assert_still_serving(rig: Rig) -> None:
    """The loop goes on stepping and its state (what /api/state serves) is there."""
    before = rig.loop.steps
    rig.periods(3)
    assert rig.loop.steps == before + 3
    state = json.loads(json.dumps(rig.loop.state_dict()))
    assert state["safety"]["tripped"] and not state["safety"]["motion_enabled"]


def recorded(events: list[dict[str, Any]], reason: str) -> list[dict[str, Any]]:
    return [e for e in events if e["kind"] == "safety-trip" and e["data"]["reason"] == reason]


# ---- the faults ------------------------------------------------------------------------

def test_motion_follows_the_commands_over_the_socket(rig: Rig) -> None:
    moving = rig.start_moving()
    assert rig.robot.moving
    assert moving[-1].trocar_mm is None and moving[-1].to_dict()["trocar_mm"] is None
    # The console's joints are the robot twin's, exactly as it reported them (it
    # samples its state, sends it, then applies the command).
    reported = rig.robot.sim.plant_state.q_mm.copy()
    sample = rig.period()
    np.testing.assert_array_equal(sample.q_mm, reported)
    assert np.any(sample.q_mm != moving[0].q_mm)
    counters = rig.loop.safety_state["plant"]["counters"]
    assert counters["received"] > 0 and sum(counters["rejected"].values()) == 0
    events = rig.close()
    assert [e["kind"] for e in events][:1] == ["safety-trip"]  # held until connected


def test_total_packet_loss_stops_motion_within_3_periods(rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("loss", 1.0)
    periods, samples = periods_until_still(rig)
    assert periods == STALE  # held from the third period without data ...
    assert "stale-sensor" not in rig.loop.status.tripped
    assert rig.loop.safety_state["clamping"] == ["stale-hold"]
    periods += periods_until_tripped(rig, "stale-sensor")
    assert periods in (STALE_TRIP, STALE_TRIP + 1)  # ... latched once 0.25 s old
    step, reason, data = rig.trips()[-1]
    assert reason == "stale-sensor" and data["values"]["age_s"] >= 0.25
    assert data["values"]["age_periods"] >= STALE_TRIP - 1
    assert step == samples[-1].step + periods - STALE
    assert_still_serving(rig)
    assert recorded(rig.close(), "stale-sensor")


def test_partial_loss_stops_only_after_3_periods_without_data(tmp_path: Path) -> None:
    rig = Rig(tmp_path / "loss.mcap", "udp")
    rig.start_moving()
    rig.robot.inject("loss", 0.4)
    lost_in_a_row = 0
    gaps = []
    for _ in range(400):
        sent = rig.robot.states_sent
        sample = rig.period()
        lost_in_a_row = 0 if rig.robot.states_sent > sent else lost_in_a_row + 1
        if np.all(sample.qdot_cmd_mm_s == 0.0):
            break
        gaps.append(lost_in_a_row)
    else:
        raise AssertionError("40 % loss never left the console 3 periods without data")
    assert lost_in_a_row == STALE  # it stopped at the third period without data ...
    assert max(gaps) < STALE and max(gaps) >= 1  # ... and not for shorter gaps
    assert rig.loop.safety_state["plant"]["counters"]["missed"] > 0
    # Short gaps hold the robot; they do not latch a trip: motion resumes by itself.
    resumed = [s for s in rig.periods(100) if np.any(s.qdot_cmd_mm_s != 0.0)]
    assert resumed and "stale-sensor" not in rig.loop.status.tripped
    assert not recorded(rig.close(), "stale-sensor")


def test_a_robot_late_by_a_few_periods_is_held_without_a_trip(rig: Rig) -> None:
    """A loaded machine: the robot's process misses its periods for a while, then
    catches up. The console holds the robot meanwhile and goes on without a trip."""
    rig.start_moving()
    for late in (STALE, 10, STALE_TRIP - 2):
        for _ in range(late):  # the console keeps time; the robot process does not run
            sample = rig.loop.tick()
            rig.clock.now += PERIOD_S
        assert sample is not None and np.all(sample.qdot_cmd_mm_s == 0.0)  # held
        assert rig.loop.safety_state["clamping"] == ["stale-hold"]
        caught_up = rig.periods(STALE + 2)
        assert np.any(caught_up[-1].qdot_cmd_mm_s != 0.0), late  # moving again
    assert rig.loop.status.tripped == ()
    assert [reason for _, reason, _ in rig.trips()] == ["disconnected"]  # before the start
    counters = rig.loop.safety_state["counters"]
    assert counters["clamped_steps"]["stale-hold"] > 0 and counters["trips"]["stale-sensor"] == 0
    assert not recorded(rig.close(), "stale-sensor")
    assert any(e["kind"] == "safety-clamp" and e["data"]["reasons"] == ["stale-hold"]
               for e in load_session(rig.path).events)


def test_a_delay_beyond_the_bound_stops_motion_and_a_short_one_does_not(rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("delay", PERIOD_S)  # one period late: still within the bound
    still = rig.periods(40)
    assert all(np.any(s.qdot_cmd_mm_s != 0.0) for s in still)
    rig.robot.inject("delay", 10 * PERIOD_S)  # from now on, ten periods late: held
    periods, _ = periods_until_still(rig)
    assert periods <= STALE
    held = rig.periods(40)
    assert all(np.all(s.qdot_cmd_mm_s == 0.0) for s in held)
    assert "stale-sensor" not in rig.loop.status.tripped  # 0.1 s old: not latched
    rig.robot.inject("delay", 2 * STALE_TRIP * PERIOD_S)  # older than the time bound
    periods_until_tripped(rig, "stale-sensor")
    trip = rig.trips()[-1]
    assert trip[1] == "stale-sensor" and trip[2]["values"]["age_s"] >= 0.25
    assert_still_serving(rig)
    assert recorded(rig.close(), "stale-sensor")


def test_garbage_is_rejected_counted_and_stops_motion_within_3_periods(rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("garbage", 1.0)
    periods, _ = periods_until_still(rig)
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    assert periods == STALE
    assert rejected["malformed"] + rejected["authentication"] + rejected["version"] >= STALE
    assert periods + periods_until_tripped(rig, "stale-sensor") <= STALE_TRIP + 1
    assert_still_serving(rig)
    assert recorded(rig.close(), "stale-sensor")


def test_a_nan_force_is_never_used_and_stops_motion_within_3_periods(rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("nan-force")
    periods, samples = periods_until_still(rig)
    assert periods == STALE
    assert all(np.isfinite(s.tau_abc_mN).all() for s in samples)
    assert rig.loop.safety_state["plant"]["counters"]["rejected"]["non-finite"] >= STALE
    assert periods + periods_until_tripped(rig, "stale-sensor") <= STALE_TRIP + 1
    assert_still_serving(rig)
    assert recorded(rig.close(), "stale-sensor")


def test_a_force_spike_above_the_limit_stops_motion_within_one_period(rig: Rig) -> None:
    moving = rig.start_moving()
    limit = rig.loop.supervisor.limits.force_limit_mN
    assert all(s.tau_norm_mN < limit for s in moving)
    rig.robot.inject("spike", 2 * limit)
    periods, samples = periods_until_still(rig)
    assert periods == 1  # the first reading above the limit already commands zero
    assert samples[-1].tau_norm_mN > limit and not samples[-1].learning
    assert rig.trips()[-1][:2] == (samples[-1].step, "force-limit")
    assert rig.loop.request(EStopReset()) is not None
    rig.period()
    assert rig.loop.status.tripped == ("force-limit",)  # refused while the force is high
    rig.robot.clear("spike")
    rig.periods(2)
    assert rig.reset()["cleared"] == ["force-limit"]
    assert recorded(rig.close(), "force-limit")


def test_the_robots_own_stop_trips_within_one_period(rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("robot-fault")
    periods, _ = periods_until_still(rig)
    assert periods == 1
    assert rig.trips()[-1][1] == "robot-fault"
    assert recorded(rig.close(), "robot-fault")


def test_a_disconnect_mid_motion_stops_it_and_the_reconnect_waits_for_a_reset(
        rig: Rig) -> None:
    rig.start_moving()
    rig.robot.inject("silent")  # a pulled cable: nothing in, nothing out
    periods, _ = periods_until_still(rig)
    # TCP sees the connection go at once; UDP sees the data go stale.
    assert periods == (1 if rig.transport == "tcp" else STALE)
    rig.periods(int(0.6 / PERIOD_S))  # longer than the disconnect timeout
    assert "disconnected" in rig.loop.status.tripped
    refused = rig.loop.request(EStopReset())
    rig.period()
    assert refused.exception() is not None  # not while the robot is away
    rig.robot.clear("silent")  # the cable is back
    rig.periods(int(3.0 / PERIOD_S) if rig.transport == "tcp" else 20)
    assert rig.loop.safety_state["plant"]["connected"]
    held = rig.periods(20)
    assert all(np.all(s.qdot_cmd_mm_s == 0.0) for s in held)  # connected, still held
    assert set(rig.reset()["cleared"]) >= {"disconnected"}
    master = rig.loop.request(SetMaster(0.05, 0.0, 0.0))
    moving = rig.periods(5)
    master.result(timeout=0)
    assert any(np.any(s.qdot_cmd_mm_s != 0.0) for s in moving)
    events = rig.close()
    assert recorded(events, "disconnected")
    assert [e["data"]["connected"] for e in events if e["kind"] == "plant-link"][-2:] == \
        [False, True]


def test_a_tcp_connection_that_breaks_as_the_robot_sends_holds_it_without_a_crash(
        tmp_path: Path) -> None:
    # The bench saw this as the console stopped: the STATE's send failed, the robot
    # dropped the console and its command in the same tick, then read that command.
    rig = Rig(tmp_path / "broken.mcap", "tcp")
    rig.start_moving()
    assert rig.robot.moving
    rig.robot._client.shutdown(socket.SHUT_WR)  # the next send fails: EPIPE
    rig.robot.tick()
    assert not rig.robot.moving and rig.robot.newest_command_sequence is None
    rig.close()


def test_a_robot_killed_and_restarted_needs_a_reset_before_it_moves(rig: Rig) -> None:
    rig.start_moving()
    rig.kill_robot()
    periods, _ = periods_until_still(rig)
    assert periods <= STALE
    periods_until_tripped(rig, "stale-sensor")
    assert_still_serving(rig)
    rig.restart_robot()
    rig.periods(int(3.0 / PERIOD_S) if rig.transport == "tcp" else 20)
    state = rig.loop.safety_state
    assert state["plant"]["connected"] and state["plant"]["restarts"] == 1
    assert "robot-restarted" in state["tripped"]
    assert not rig.robot.moving  # the new robot got only disabled commands
    rig.reset()
    master = rig.loop.request(SetMaster(0.05, 0.0, 0.0))
    rig.periods(5)
    master.result(timeout=0)
    assert rig.robot.moving
    events = rig.close()
    assert recorded(events, "robot-restarted") and recorded(events, "stale-sensor")


def test_single_bad_packets_are_rejected_and_counted_without_stopping(tmp_path: Path
                                                                      ) -> None:
    rig = Rig(tmp_path / "bad.mcap", "udp")
    rig.start_moving()
    robot, peer = rig.robot, rig.robot._peer
    q = tuple(float(v) for v in robot.sim.plant_state.q_mm)
    outside = (float(rig.loop.robot.joint_upper_mm[0]) + 5.0, *q[1:])
    link = robot._keys.link  # packets the robot itself could have sent
    bad = [
        rp.encode(rp.State(robot.session, robot._sequence + 1, 0, 0, 0, outside,
                           (0.0, 0.0, 0.0)), link),                # out of range
        rp.encode(rp.State(robot.session, 1, 0, 0, 0, q, (0.0, 0.0, 0.0)), link),  # old
        rp.encode(rp.Command(robot.session, robot._sequence + 2, 0, 1, (0.0,) * 5), link),
        b"RM\x03" + bytes(97),                                      # another version
    ]
    for data in bad:
        robot.sock.sendto(data, peer)
    moving = rig.periods(10)
    assert all(np.any(s.qdot_cmd_mm_s != 0.0) for s in moving)
    assert all(np.abs(s.q_mm - q).max() < 1.0 for s in moving)  # never used
    rejected = rig.loop.safety_state["plant"]["counters"]["rejected"]
    assert rejected["out-of-range"] == 1 and rejected["out-of-order"] >= 1
    assert rejected["malformed"] >= 1 and rejected["version"] == 1
    assert rig.loop.supervisor.motion_allowed
    rig.close()


def test_a_robot_session_is_a_valid_recording(tmp_path: Path) -> None:
    rig = Rig(tmp_path / "valid.mcap", "udp")
    rig.start_moving()
    rig.robot.inject("spike", 5000.0)
    rig.periods(3)
    rig.close()
    session = load_session(tmp_path / "valid.mcap")
    assert session.samples and session.samples[-1]["trocar_mm"] is None
    assert {"safety-trip", "safety-reset", "plant-link", "master"} <= \
        {e["kind"] for e in session.events}
    with open(tmp_path / "valid.mcap", "rb") as stream:
        for schema, _, message in make_reader(stream).iter_messages():
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                json.loads(message.data))
    assert session.sample_objects()[-1].to_dict() == session.samples[-1]
