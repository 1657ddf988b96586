"""Any recording of the console's control loop re-simulates exactly.

Random operator scripts (seeded) drive the loop the console runs (server.runtime.loop, built
from the console's LoopSpec, ticked by hand so faster than real time) while
`sessions.live.LiveRecording` records it, starting and stopping at random moments;
every recording is then re-run (sessions/resim.py) and compared, sample by sample and
field by field, bit for bit.
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.requests import (
    EStop,
    EStopReset,
    Pause,
    PlayPreset,
    Reset,
    ResetLearning,
    Resume,
    RotateEye,
    SetMaster,
    SetParams,
)
from controller.scenario import load_scenario
from server.runtime.loop import ControlLoop, LoopSpec
from server.runtime.presets import paper_presets
from server.web.app import live_scenario
from sessions.live import LiveRecording
from sessions.reader import load_session
from sessions.resim import resimulate

PERIOD_S = 0.01  # the console's default


def console_loop(overrides: list[str] | None = None) -> ControlLoop:
    """The loop `rcm-console serve` runs in its child process, here in this one."""
    scenario = load_scenario("phantom-master-slave", overrides)
    return LoopSpec(live_scenario(scenario, PERIOD_S), paper_presets(scenario)).build()


def exact(value: dict[str, Any]) -> str:
    """A sample dict as text that tells every float apart (repr round-trips doubles)."""
    return json.dumps(value, sort_keys=True)


def assert_resimulates_exactly(path: Path) -> int:
    """Re-run the recording at `path`; every sample equal in every field. Returns the
    number of samples."""
    session = load_session(path)
    result = resimulate(session)
    assert result.identical, (path.name, result.first_difference)
    assert result.filled_steps == 0
    rerun = [exact(result.rerun[j].to_dict()) for j in result.rerun_for_original]
    assert rerun == [exact(s) for s in session.samples]
    assert len(result.rerun) == len(session.samples)
    return len(session.samples)


class OperatorScript:
    """A random operator at the console: one action, then a random number of ticks,
    over and over; requests that the loop refuses (motion while stopped, bad values)
    are part of the script too."""

    def __init__(self, loop: ControlLoop, recording: LiveRecording, seed: int) -> None:
        self.loop = loop
        self.recording = recording
        self.rng = random.Random(seed)
        self.ticks = 0
        self.live_samples: dict[str, list[dict[str, Any]]] = {}
        self._current: list[dict[str, Any]] | None = None
        actions: list[tuple[int, Callable[[], Any]]] = [
            (6, self.master), (2, self.stop_master), (2, self.signal_set), (1, self.sweep),
            (3, self.rotate_eye), (3, self.params), (1, self.bad_params),
            (2, self.strategy), (1, self.reset_learning), (2, self.reset), (2, self.pause),
            (1, self.estop), (4, self.estop_reset), (2, self.toggle_recording)]
        self.actions = [action for weight, action in actions for _ in range(weight)]

    def run(self, max_ticks: int) -> None:
        self.toggle_recording()
        while self.ticks < max_ticks:
            self.rng.choice(self.actions)()
            self.tick(self.rng.choice((1, 2, 5, 20, 60, 150)))
        if self.recording.recording:
            self.toggle_recording()

    def tick(self, n: int) -> None:
        for _ in range(n):
            sample = self.loop.tick()
            self.ticks += 1
            if sample is not None and self._current is not None:
                self._current.append(sample.to_dict())

    def uniform(self, bound: float) -> float:
        return self.rng.choice((0.0, self.rng.uniform(-bound, bound)))

    # ---- the actions -----------------------------------------------------------------

    def master(self) -> None:
        fast = self.rng.random() < 0.2  # up to the virtual master's bounds
        theta, insertion = (0.5, 5.0) if fast else (0.08, 0.4)
        self.loop.request(SetMaster(self.uniform(theta), self.uniform(theta),
                                    self.uniform(insertion)))

    def stop_master(self) -> None:
        self.loop.request(SetMaster(0.0, 0.0, 0.0))

    def signal_set(self) -> None:
        self.loop.request(PlayPreset("signal-set"))
        if self.rng.random() < 0.5:
            self.tick(850)  # to its end (800 steps at 10 ms), often

    def sweep(self) -> None:
        self.loop.request(PlayPreset("sweep"))

    def rotate_eye(self) -> None:
        axis = (self.rng.uniform(-1, 1), self.rng.uniform(-1, 1), self.rng.uniform(-0.2, 0.2))
        self.loop.request(RotateEye(self.rng.uniform(-0.2, 0.2), axis,
                             self.rng.choice((0.0, 0.05, 0.5, 1.3))))

    def params(self) -> None:
        choices = {"beta_mN": lambda: self.rng.uniform(0, 250),
                   "c_mN": lambda: self.rng.uniform(0, 200),
                   "l_r": lambda: self.rng.choice((0.5, 1.0, 2.0, 4.0)),
                   "airs_C": lambda: self.rng.uniform(0.1, 1.5),
                   "thetadot_max_rad_s": lambda: self.rng.uniform(0.05, 0.4),
                   "strategy": lambda: self.rng.choice(("fixed", "adaptive", "airs"))}
        keys = self.rng.sample(sorted(choices), self.rng.randint(1, 3))
        self.loop.request(SetParams({key: choices[key]() for key in keys}))

    def bad_params(self) -> None:
        self.loop.request(SetParams(self.rng.choice(({"beta_mN": -1.0}, {"strategy": "telepathy"},
                                              {"no_such": 1.0}, {}))))

    def strategy(self) -> None:
        self.loop.request(SetParams({"strategy": self.rng.choice(("fixed", "adaptive", "airs"))}))

    def reset_learning(self) -> None:
        self.loop.request(ResetLearning())

    def reset(self) -> None:
        self.loop.request(Reset())

    def pause(self) -> None:
        self.loop.request(Pause())
        self.tick(self.rng.choice((1, 3, 10)))
        if self.rng.random() < 0.5:
            self.rng.choice(self.actions)()  # an action while paused
            self.tick(2)
        self.loop.request(Resume())

    def estop(self) -> None:
        self.loop.request(EStop())

    def estop_reset(self) -> None:
        self.loop.request(EStopReset())

    def toggle_recording(self) -> None:
        if self.recording.recording:
            self.recording.stop()
            self._current = None
        else:
            state = self.recording.start(f"script-{len(self.live_samples)}")
            self._current = self.live_samples.setdefault(state["file"], [])


# Safety limits per seed: lower ones make the script trip and clamp more often.
@pytest.mark.parametrize(("seed", "force_limit_mN", "max_joint_speed_mm_s"),
                         [(1, 1500.0, 20.0), (2, 400.0, 20.0), (3, 800.0, 1.0),
                          (4, 400.0, 0.5), (5, 1500.0, 2.0), (6, 600.0, 20.0)])
def test_random_operator_scripts_resimulate_exactly(
        tmp_path: Path, seed: int, force_limit_mN: float, max_joint_speed_mm_s: float) -> None:
    loop = console_loop([f"safety.force_limit_mN={force_limit_mN}",
                         f"safety.max_joint_speed_mm_s={max_joint_speed_mm_s}"])
    recording = LiveRecording(loop, tmp_path)
    script = OperatorScript(loop, recording, seed)
    script.run(max_ticks=2000)
    assert script.live_samples
    for name, live in script.live_samples.items():
        session = load_session(tmp_path / name)
        assert [exact(s) for s in session.samples] == [exact(s) for s in live]
        assert_resimulates_exactly(tmp_path / name)


def test_the_whole_signal_set_preset_resimulates_exactly(tmp_path: Path) -> None:
    """The panel's "Paper signal set" played to its end at the console's period, with
    its eye rotation, recorded from before it starts until after it has ended."""
    loop = console_loop()
    recording = LiveRecording(loop, tmp_path)
    state = recording.start("signal-set")
    loop.tick()
    loop.request(PlayPreset("signal-set"))
    steps = 0
    while loop.tick() is not None and loop.status.preset is not None:
        steps += 1
    for _ in range(5):
        loop.tick()
    recording.stop()
    assert steps > 700  # 80 of the paper's 0.1 s steps at 10 ms
    session = load_session(tmp_path / state["file"])
    ended = [e for e in session.events if e["data"].get("preset_ended") == "signal-set"]
    assert [e["data"]["reason"] for e in ended] == ["finished"]
    assert {"eye-rotation", "master"} <= {e["kind"] for e in session.events}
    assert assert_resimulates_exactly(tmp_path / state["file"]) == steps + 7
