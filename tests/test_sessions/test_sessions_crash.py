"""SIGKILL mid-recording: recover gives a readable, indexed file; at most ~1 s is lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from support.sessions import scripted_session

from sessions.reader import SessionError, load_session
from sessions.recover import recover_session
from sessions.resim import resimulate

# A recording process: a hand-written real-time loop at 50 Hz feeding a Recorder, which
# prints the wall-clock stamp of every sample it has handed over.
RECORDING_PROCESS = textwrap.dedent("""
    import sys, time
    import numpy as np
    from controller.scenario import load_scenario
    from controller.simulation import Simulation
    from controller.step import OperatorCommand
    from sessions.recording import Recorder, session_metadata

    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    recorder = Recorder(sys.argv[1], session_metadata(scenario, sim.params, sim.seed))
    command = OperatorCommand(np.array([0.02, 0.0]), 0.05)
    while True:
        if sim.step_index == 20:
            event = sim.rotate_eye(0.05, (1.0, 0.0, 0.0), 0.5)
            recorder.event("eye-rotation", sim.step_index, sim.plant_state.t_s,
                           {"angle_rad": 0.05, "axis": [1.0, 0.0, 0.0], "duration_s": 0.5})
        sample = sim.step(command)
        recorder.sample(sample)
        print(sample.step, time.time_ns(), flush=True)
        time.sleep(0.02)
""")

# The recorder promises to lose at most about one second; it flushes every 0.5 s.
MAX_LOSS_S = 1.0


def _rcm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True,
                          text=True)


def _record_and_kill(path, run_s: float = 3.0) -> tuple[int, int]:
    """Start the recording process, SIGKILL it after run_s; return the last step it
    handed over and the wall-clock time of the kill (ns)."""
    process = subprocess.Popen([sys.executable, "-c", RECORDING_PROCESS, str(path)],
                               stdout=subprocess.PIPE, text=True)
    try:
        handed = []
        started = None
        for line in process.stdout:
            handed.append(line)
            started = started or time.monotonic()
            if time.monotonic() - started >= run_s:
                break
        killed_ns = time.time_ns()
        os.kill(process.pid, signal.SIGKILL)
        handed += process.stdout.read().splitlines()
    finally:
        process.kill()
        process.wait()
        process.stdout.close()
    assert handed, "the recording process printed nothing"
    last_step = int(handed[-1].split()[0])
    return last_step, killed_ns


@pytest.fixture(scope="module")
def killed_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("crash") / "killed.mcap"
    last_step, killed_ns = _record_and_kill(path)
    return path, last_step, killed_ns


def test_a_killed_recording_is_refused_with_advice(killed_recording):
    path, _, _ = killed_recording
    with open(path, "rb") as stream, pytest.raises(McapError):
        list(make_reader(stream).iter_messages())  # the stock reader gives up
    with pytest.raises(SessionError, match="sessions recover"):
        load_session(path)
    inspected = _rcm("sessions", "inspect", str(path))
    assert inspected.returncode == 2 and "sessions recover" in inspected.stderr


def test_recover_salvages_all_but_the_last_second(killed_recording, tmp_path):
    path, last_step, killed_ns = killed_recording
    before = path.read_bytes()
    output = tmp_path / "recovered.mcap"
    done = _rcm("sessions", "recover", str(path), "-o", str(output), "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["intact"] is False and report["output"] == str(output)
    assert path.read_bytes() == before  # the damaged file is left as it was

    session = load_session(output)  # readable, indexed
    with open(output, "rb") as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None and summary.chunk_indexes
    steps = [s["step"] for s in session.samples]
    assert steps == list(range(len(steps)))  # nothing missing before the cut
    assert report["samples"] == len(steps)
    lost_s = (killed_ns - session.sample_log_times_ns[-1]) / 1e9
    print(f"samples lost to the SIGKILL: {lost_s:.2f} s ({last_step - steps[-1]} steps)")
    assert lost_s <= MAX_LOSS_S, f"lost {lost_s:.2f} s of samples"
    assert last_step - steps[-1] <= MAX_LOSS_S / 0.02 + 5
    assert session.metadata["scenario"] == "phantom-master-slave"
    assert session.summary["samples"] == len(steps)
    assert [e["kind"] for e in session.events] == ["eye-rotation"]
    # What was salvaged re-simulates exactly.
    assert resimulate(session).identical

    listed = _rcm("sessions", "inspect", str(output), "--json")
    assert listed.returncode == 0, listed.stderr
    assert json.loads(listed.stdout)["samples"] == len(steps)


def test_recover_in_place_keeps_the_damaged_file(killed_recording, tmp_path):
    path, _, _ = killed_recording
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(path.read_bytes())
    report = recover_session(copy, in_place=True)
    assert report.output == copy
    assert (tmp_path / "copy.mcap.damaged").read_bytes() == path.read_bytes()
    assert load_session(copy).samples
    again = recover_session(copy, tmp_path / "again.mcap")  # now intact: nothing to do
    assert again.intact and not (tmp_path / "again.mcap").exists()


def test_recover_refuses_what_it_cannot_help(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    bad = _rcm("sessions", "recover", str(text))
    assert bad.returncode == 2 and "not an MCAP file" in bad.stderr
    assert text.read_text() == "hello\n"
    assert not list(tmp_path.glob("*recover*"))
    intact = tmp_path / "run.mcap"
    scripted_session(intact)
    done = _rcm("sessions", "recover", str(intact))
    assert done.returncode == 0 and "intact" in done.stdout
    taken = tmp_path / "taken.mcap"
    taken.write_text("x")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(intact.read_bytes()[:-100])
    refused = _rcm("sessions", "recover", str(cut), "-o", str(taken))
    assert refused.returncode == 2 and "already exists" in refused.stderr
    assert taken.read_text() == "x"
