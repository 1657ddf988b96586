"""server.reproduce.robustness: the cases load, the checks and rates count what they
say, and a small real run through the worker pool judges both modes."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.cli import run_console

from controller.scenario import load_scenario
from server.reproduce.experiments import RunOutcome, RunSpec, run_all
from server.reproduce.robustness import (
    MAPS,
    SCENARIO,
    STEPS_S,
    case_specs,
    judged,
    map_cases,
    map_table,
    rates,
    variations,
    worse_than_paper,
    write_robustness,
)
from server.reproduce.sweep import execute_with_recovery


def test_every_case_loads_at_both_steps_and_changes_its_condition() -> None:
    conditions = {v.condition for v in variations()}
    assert {"eye-rotation axis", "eye-rotation angle", "tissue stiffness", "slip force",
            "RCM depth error", "trocar lateral offset", "thetadot_max", "l_r unit",
            "master signal"} <= conditions
    alone = [(f"{v.condition}: {v.value}", v.overrides, True) for v in variations()]
    # A map's grid holds the calibration too.
    mapped = [(*case, False) for chosen in MAPS for case in map_cases(chosen)]
    for label, overrides, changes in alone + mapped:
        for step_s in STEPS_S:
            step = f"run.step_s={step_s}"
            scenario = load_scenario(SCENARIO, [*overrides, step])
            assert scenario.step_s == step_s
            if changes and overrides:
                assert scenario.raw != load_scenario(SCENARIO, [step]).raw, label


def outcome(spec: RunSpec, recovery_s: float | None, mean_force: float = 100.0
            ) -> RunOutcome:
    return RunOutcome(spec, {"recovery_s": recovery_s, "force_2_steps_after_mN": 150.0,
                             "mean_force_mN": mean_force, "theta1_range_rad": 0.2,
                             "theta2_range_rad": 0.0}, None)


def test_judged_rates_and_worse_than_paper_count_what_they_say() -> None:
    specs = case_specs([("a", ()), ("b", ("eye.slip_force_mN=800.0",))], seeds=[0, 1])
    # Per case, step and seed: fixed, paper, rcm-shift.
    assert [s.strategy for s in specs[:3]] == ["fixed", "adaptive", "adaptive"]
    assert len(specs) == 2 * len(STEPS_S) * 2 * 3
    recovery = {("a", "paper"): 0.1, ("a", "rcm-shift"): 0.3,  # shift fails case a
                ("b", "paper"): None, ("b", "rcm-shift"): 0.2}
    outcomes = []
    for spec in specs:
        if spec.strategy == "fixed":
            outcomes.append(outcome(spec, None, mean_force=400.0))
            continue
        mode = spec.human_caused_mode
        late = recovery[(spec.config, mode)]
        # Seed 1 of case b in rcm-shift misses the window: the case does not pass.
        if spec.config == "b" and mode == "rcm-shift" and spec.seed == 1:
            late = 0.25
        outcomes.append(outcome(spec, late))
    rows = judged(outcomes)
    assert len(rows) == 2 * len(STEPS_S) * 2 * 2
    assert all(r["force_reduction_pct"] == pytest.approx(75.0) for r in rows)
    by_mode = {(r["mode"], r["step_s"]): r for r in rates(rows)}
    for step_s in STEPS_S:
        assert by_mode[("paper", step_s)]["recovered"] == 0.5
        assert by_mode[("paper", step_s)]["not_recovered"] == ["b"]
        assert by_mode[("rcm-shift", step_s)]["recovered"] == 0.0
        assert by_mode[("rcm-shift", step_s)]["reduction_ok"] == 1.0
        assert by_mode[("rcm-shift", step_s)]["range_ok"] == 1.0
    worse = worse_than_paper(rows)
    assert [(w["case"], w["checks"]) for w in worse] == [("a", ["recovered"])] * len(STEPS_S)
    assert worse[0]["paper_recovery_s"] == pytest.approx(0.1)
    assert worse[0]["rcm-shift_recovery_s"] == pytest.approx(0.3)


def test_a_small_real_run_judges_both_modes_and_writes_its_maps(tmp_path: Path) -> None:
    chosen = MAPS[1]  # eye-rotation axis x tissue stiffness
    pairs = [pair for pair in map_cases(chosen)
             if pair[0] in ("y | x1", "x | x1")]
    outcomes = run_all(case_specs(pairs, [0]), jobs=2, work=execute_with_recovery)
    rows = judged(outcomes)
    recovered = {(r["case"], r["mode"], r["step_s"]): r["recovered"] for r in rows}
    # The eye turned about y: the paper's module does not recover at 0.1 s, rcm-shift
    # does (tests/test_controller/test_rcm_shift.py has the same case on its own).
    assert not recovered[("y | x1", "paper", 0.1)]
    assert recovered[("y | x1", "rcm-shift", 0.1)]
    results = {"scenario": SCENARIO, "seeds": [0], "recovery_within_s": 0.2,
               "rates": rates(rows), "worse_than_paper": worse_than_paper(rows),
               "cases": rows, "maps": [{"name": chosen.name,
                                        "rows": map_table(chosen, rows)}]}
    written = write_robustness(tmp_path, results)
    names = {path.name for path in written}
    assert {"robustness.json", "robustness.md"} <= names
    assert {f"recovery__eye-rotation_axis__tissue_stiffness__{s:g}s.png"
            for s in STEPS_S} <= names
    assert "| rcm-shift | 0.1 s | 2 |" in (tmp_path / "robustness.md").read_text()


def test_bad_seeds_exit_2_with_one_line(tmp_path: Path) -> None:
    result = run_console("robustness", "--seeds", "3-1", "--out", str(tmp_path / "r"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "seed" in result.stderr
