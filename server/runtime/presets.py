"""Master presets: a scripted master signal or a sweep the loop plays by twin time.

`paper_presets` gives the paper's two, the master signal set (Fig. 4-5) and the sweep
(Fig. 6-7), from the served scenario or the built-in phantom ones.
"""

from __future__ import annotations

from dataclasses import dataclass

from controller.master import Feedback, MasterScript, Segment, SweepOperator
from controller.scenario import Scenario, load_scenario
from controller.simulation import Sample
from controller.step import OperatorCommand
from controller.twin.plant import EyeRotation


@dataclass(frozen=True)
class ScriptPreset:
    """A piecewise-constant master signal, its segments in seconds of twin time, the
    same at any loop period. events: eye rotations, start_s relative to the start of the
    preset."""

    name: str
    description: str
    segments: tuple[Segment, ...]
    events: tuple[EyeRotation, ...] = ()

    def start(self, t0_s: float) -> _ScriptRun:
        return _ScriptRun(self, t0_s)


@dataclass(frozen=True)
class SweepPreset:
    """Back and forth at theta_rad_s, reversing at a joint bound or a stall (Fig. 6-7),
    for `legs` legs or max_duration_s of twin time."""

    name: str
    description: str
    theta_rad_s: tuple[float, float]
    legs: int
    max_duration_s: float

    def start(self, t0_s: float) -> _SweepRun:
        return _SweepRun(self, t0_s)


class _ScriptRun:
    def __init__(self, preset: ScriptPreset, t0_s: float) -> None:
        self.preset = preset
        self.t0_s = t0_s
        self.script = MasterScript(list(preset.segments))
        self.pending_events = list(preset.events)

    def command(self, t_s: float) -> OperatorCommand:
        return self.script.command(t_s - self.t0_s)

    def due_events(self, t_s: float) -> list[EyeRotation]:
        due = [e for e in self.pending_events if t_s - self.t0_s >= e.start_s - 1e-9]
        self.pending_events = [e for e in self.pending_events if e not in due]
        return due

    def observe(self, sample: Sample) -> None:
        pass

    def done(self, t_s: float) -> bool:
        return self.script.done(t_s - self.t0_s) and not self.pending_events


class _SweepRun:
    def __init__(self, preset: SweepPreset, t0_s: float) -> None:
        self.preset = preset
        self.t0_s = t0_s
        self.sweep = SweepOperator(preset.theta_rad_s, preset.legs)

    def command(self, t_s: float) -> OperatorCommand:
        return self.sweep.command()

    def due_events(self, t_s: float) -> list[EyeRotation]:
        return []

    def observe(self, sample: Sample) -> None:
        self.sweep.observe(Feedback(sample.at_limit, sample.theta_rate_rad_s))

    def done(self, t_s: float) -> bool:
        return self.sweep.done() or t_s - self.t0_s >= self.preset.max_duration_s


Preset = ScriptPreset | SweepPreset
PresetRun = _ScriptRun | _SweepRun


def paper_presets(scenario: Scenario) -> dict[str, Preset]:
    """The paper's master signal set (Fig. 4-5) and sweep (Fig. 6-7) as presets.

    Each comes from the served scenario when its master is of that kind (so an edited
    scenario file plays its own script), else from the built-in phantom scenario.
    """
    script_source = scenario if scenario.master.kind == "script" else \
        load_scenario("phantom-master-slave")
    sweep_source = scenario if scenario.master.kind == "sweep" else \
        load_scenario("phantom-sweep")
    signal_set = ScriptPreset(
        name="signal-set",
        description=f"master signal set of {script_source.name}, with its eye rotations",
        segments=script_source.master.segments, events=script_source.events)
    sweep_master = sweep_source.master
    sweep = SweepPreset(
        name="sweep", description=f"back-and-forth sweep of {sweep_source.name}",
        theta_rad_s=sweep_master.theta_rad_s, legs=sweep_master.legs,
        max_duration_s=sweep_master.max_duration_s)
    return {signal_set.name: signal_set, sweep.name: sweep}
