"""The control loop in a child process: same requests, same samples, exact hand-over
to a recorder, and a dead child stops motion without taking the parent down."""

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import websockets.sync.client as ws_client
from support import polling
from support.console import served_console
from support.loop import FakeRecorder

from controller.requests import (
    EStop,
    EStopReset,
    Pause,
    PlayPreset,
    Resume,
    RotateEye,
    SetMaster,
    SetParams,
)
from controller.scenario import load_scenario
from server.runtime.cpus import FIFO_PRIORITY, dedicated_cpu
from server.runtime.loop import CommandRejectedError, LoopSpec
from server.runtime.loop_child import STATE_PERIOD_S
from server.runtime.loop_process import LoopProcess
from server.runtime.presets import paper_presets
from server.web.app import live_scenario

PERIOD_S = 0.005


def spec(period_s: float = PERIOD_S) -> LoopSpec:
    scenario = load_scenario("phantom-master-slave")
    return LoopSpec(live_scenario(scenario, period_s), paper_presets(scenario))


wait_for = polling.waiter(10.0, poll_s=0.01)


@pytest.fixture
def loop() -> Iterator[LoopProcess]:
    process = LoopProcess(spec())
    process.start()
    try:
        yield process
    finally:
        process.stop()


def test_requests_answer_as_in_process_and_the_status_follows(loop: LoopProcess) -> None:
    assert loop.running and loop.plant_kind == "twin"
    result = loop.request(SetParams({"beta_mN": 80.0})).result(5)
    assert result["params"]["beta_mN"] == 80.0 and result["step"] >= 0
    assert loop.status.params.beta_mN == 80.0  # current once the future is done
    with pytest.raises(ValueError, match="beta"):
        loop.request(SetParams({"beta_mN": -1.0})).result(5)
    assert loop.status.params.beta_mN == 80.0  # nothing changed
    with pytest.raises(ValueError, match="unknown preset"):
        loop.request(PlayPreset("no-such-preset")).result(5)
    with pytest.raises(ValueError, match="unknown loop request"):
        loop._call("stop").result(5)
    loop.request(EStop()).result(5)
    assert loop.status.estop
    with pytest.raises(CommandRejectedError, match="emergency stop"):
        loop.request(SetMaster(0.1, 0.0, 0.0)).result(5)
    loop.request(EStopReset()).result(5)
    assert not loop.status.estop


def test_samples_are_the_in_process_loop_samples_bit_for_bit(loop: LoopProcess) -> None:
    # Subscribed after the start, so the first few steps are missed; the twin is
    # deterministic (seeded) and idle, so step k is the same in both loops.
    buffer = loop.subscribe("test", maxlen=1000)
    wait_for(lambda: len(buffer) >= 40)
    received = buffer.drain()
    steps = [s.step for s in received]
    assert steps == list(range(steps[0], steps[0] + len(steps)))  # none lost, in order
    reference = spec().build()
    expected = {}
    while len(expected) <= steps[-1]:
        sample = reference.tick()
        expected[sample.step] = sample
    for sample in received:
        assert sample.to_dict() == expected[sample.step].to_dict()


def test_an_attached_sink_starts_exactly_at_the_captured_state(loop: LoopProcess) -> None:
    loop.request(PlayPreset("signal-set")).result(5)
    time.sleep(0.1)
    collector = FakeRecorder()
    attachment = loop.attach(collector, collector.event).result(5)
    assert attachment.twin_state.step_index == attachment.step
    assert attachment.params == loop.status.params
    loop.request(RotateEye(0.05, (0.0, -1.0, 0.0), 0.1, source="test")).result(5)
    wait_for(lambda: len(collector.samples) >= 30)
    steps = [s.step for s in collector.samples]
    assert steps[0] == attachment.step
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    kinds = [e[0] for e in collector.events]
    assert "eye-rotation" in kinds and all(e[1] >= attachment.step for e in collector.events)
    loop.detach(collector, collector.event).result(5)
    count = len(collector.samples)
    time.sleep(0.1)
    assert len(collector.samples) == count


def test_a_detached_recorder_has_everything_before_the_detach_and_nothing_after(
        loop: LoopProcess) -> None:
    collector = FakeRecorder()
    loop.attach(collector, collector.event).result(5)
    time.sleep(0.05)
    rotated = loop.request(RotateEye(0.05, (0.0, -1.0, 0.0), 0.1, source="test")).result(5)
    loop.detach(collector, collector.event).result(5)  # at once after the change
    assert [e[1] for e in collector.events if e[0] == "eye-rotation"] == [rotated["step"]]
    steps = [s.step for s in collector.samples]
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    count = len(collector.samples)
    time.sleep(0.1)
    assert len(collector.samples) == count


def test_a_malformed_request_is_answered_and_the_loop_keeps_serving(
        loop: LoopProcess) -> None:
    with pytest.raises(RuntimeError, match="TypeError"):
        loop._call("request", no_such_argument=1.0).result(5)
    with pytest.raises(ValueError, match="unknown loop request 'set_master'"):
        loop._call("request", request="set_master").result(5)
    with pytest.raises(ValueError, match="unknown loop request"):
        loop._call("set_master", theta1_rad_s=0.1).result(5)
    assert loop.request(SetParams({"c_mN": 90.0})).result(5)["params"]["c_mN"] == 90.0
    assert loop.running


def test_the_state_keeps_coming_while_no_sample_is_made(loop: LoopProcess) -> None:
    loop.request(Pause()).result(5)
    assert loop.status.paused
    before = loop.stats()
    time.sleep(0.5)
    after = loop.stats()
    assert after["ticks"] > before["ticks"] + 0.2 / PERIOD_S  # the loop ticks, paused
    assert after["steps"] == before["steps"]
    loop.request(Resume()).result(5)


def test_timing_counts_every_period(loop: LoopProcess) -> None:
    before = loop.timing()
    time.sleep(0.3)
    after = loop.timing()
    ticks = after["ticks"] - before["ticks"]
    assert 0.3 / PERIOD_S * 0.5 < ticks < 0.3 / PERIOD_S * 1.5
    counted = int((after["period_error_counts"] - before["period_error_counts"]).sum())
    assert abs(counted - ticks) <= 1


def test_a_dead_child_stops_the_loop_not_the_parent(loop: LoopProcess) -> None:
    buffer = loop.subscribe("test")
    wait_for(lambda: len(buffer) > 0)
    pending = loop.stats()["process"]["pid"]
    os.kill(pending, signal.SIGKILL)
    wait_for(lambda: not loop.running)
    with pytest.raises(CommandRejectedError, match="exited"):
        loop.request(SetMaster(0.0, 0.0, 0.0)).result(5)
    assert loop.state_dict() is not None  # the last state stays readable
    loop.stop()  # and stopping it again is harmless


def test_a_loop_that_cannot_be_built_fails_to_start_with_the_reason() -> None:
    broken = dataclasses.replace(spec(), scenario=dataclasses.replace(
        spec().scenario, urdf="/nonexistent/robot.urdf"))
    process = LoopProcess(broken)
    with pytest.raises(RuntimeError, match="nonexistent"):
        process.start()
    assert not process.running


@pytest.mark.slow  # a subprocess of the command line: its imports take seconds
def test_the_child_exits_when_its_parent_is_killed() -> None:
    script = textwrap.dedent("""
        import time
        from controller.scenario import load_scenario
        from server.web.app import live_scenario
        from server.runtime.loop import LoopSpec
        from server.runtime.loop_process import LoopProcess
        loop = LoopProcess(LoopSpec(live_scenario(load_scenario("phantom-master-slave"),
                                                  0.005), {}))
        loop.start()
        print(loop.stats()["process"]["pid"], flush=True)
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script],
                              stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        parent.kill()
        parent.wait(10)

        def child_gone() -> bool:
            try:
                os.kill(child_pid, 0)
            except ProcessLookupError:
                return True
            with open(f"/proc/{child_pid}/stat") as stat:  # reaped later, but exited
                return stat.read().split()[2] == "Z"

        wait_for(child_gone, timeout_s=10)
    finally:
        parent.kill()
        parent.wait(10)


def test_the_reader_keeps_up_with_a_1_khz_loop() -> None:
    """A thousand samples of a 1 kHz loop, every step, none dropped on the pipe. The
    count waits for the loop: a fixed second, which also held the child's start, saw
    463 samples on a loaded machine (a fresh check failed on it)."""
    process = LoopProcess(spec(0.001))
    process.start()
    try:
        buffer = process.subscribe("test", maxlen=10_000)
        wait_for(lambda: len(buffer) >= 1000, timeout_s=30, what="a thousand samples")
        received = buffer.drain()
        assert np.all(np.diff([s.step for s in received]) == 1)
        assert process.stats()["dropped"]["pipe"] == 0
    finally:
        process.stop()


def test_a_console_whose_loop_died_says_so_and_refuses_motion(tmp_path: Any) -> None:
    with served_console(tmp_path, token=None, period_s=PERIOD_S) as served, \
            ws_client.connect(served.ws_url + "/api/stream") as stream:
        json.loads(stream.recv(timeout=10))
        os.kill(served.console.loop.stats()["process"]["pid"], signal.SIGKILL)

        def told() -> bool:
            message = json.loads(stream.recv(timeout=10))
            return not message["loop"]["process"]["alive"]

        wait_for(told)
        assert served.http.get("/api/state").json()["loop"]["process"]["alive"] is False
        health = served.http.get("/api/health")
        assert health.status_code == 503 and "exited" in health.json()["detail"]
        refused = served.http.post("/api/master", json={"theta1_rad_s": 0.1})
        assert refused.status_code == 409 and "exited" in refused.text


@pytest.mark.skipif(dedicated_cpu() is None, reason="one CPU: nothing to dedicate")
def test_the_loop_process_runs_on_its_dedicated_cpu_with_all_its_threads() -> None:
    cpu = dedicated_cpu()
    process = LoopProcess(spec(), cpu)
    process.start()
    try:
        pid = process.stats()["process"]["pid"]
        threads = os.listdir(f"/proc/{pid}/task")
        assert len(threads) >= 3  # the loop, its sender and the request reader
        assert all(os.sched_getaffinity(int(t)) == {cpu} for t in threads)
    finally:
        process.stop()


@pytest.mark.parametrize(("period_s", "spin_s", "policy"), [
    (0.01, 0.001, os.SCHED_FIFO),   # the console's twin: spins a tenth of its period
    (0.001, 0.001, os.SCHED_OTHER),  # 1 kHz, spinning throughout: FIFO would starve
])
def test_a_loop_that_spins_little_runs_at_fifo_with_all_its_threads(
        period_s: float, spin_s: float, policy: int) -> None:
    scenario = load_scenario("phantom-master-slave")
    process = LoopProcess(LoopSpec(live_scenario(scenario, period_s),
                                   paper_presets(scenario), spin_s=spin_s))
    process.start()
    try:
        pid = process.stats()["process"]["pid"]
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        policies = {os.sched_getscheduler(t) for t in threads}
        if policy == os.SCHED_FIFO and policies == {os.SCHED_OTHER}:
            with contextlib.suppress(OSError):  # is it refused to this user?
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(1))
                pytest.fail("SCHED_FIFO is allowed, yet the loop's process is not at it")
            pytest.skip("this user may not use SCHED_FIFO")
        assert policies == {policy}
        if policy == os.SCHED_FIFO:
            # The loop's thread below the threads that carry requests and replies.
            priorities = sorted(os.sched_getparam(t).sched_priority for t in threads)
            assert priorities.count(FIFO_PRIORITY) == 1
            assert set(priorities) == {FIFO_PRIORITY, FIFO_PRIORITY + 1}
    finally:
        process.stop()


def test_a_status_listener_hears_a_change_before_its_request_is_answered(
        loop: LoopProcess) -> None:
    heard: list[float] = []
    loop.add_status_listener(lambda: heard.append(loop.status.params.beta_mN))
    loop.request(SetParams({"beta_mN": 81.0})).result(5)
    assert heard and heard[-1] == 81.0
    count = len(heard)
    loop.request(SetParams({"beta_mN": 81.0})).result(5)  # the same status: no call
    time.sleep(2 * STATE_PERIOD_S)  # nor for the periodic state that does not change it
    assert len(heard) == count
