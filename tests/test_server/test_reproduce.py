"""`rcm-console reproduce`: a reproduction writes valid files, and the relations the
paper reports hold on it (Fig. 6 trends, Table I ordering and thresholds).

One reproduction with 10 repeats, as in the paper, runs once for the module (about 15-25 s
on 2 cores). No test compares with a fixed number of the twin: the tests check relations
computed from the run itself, so a recalibration does not make them stale.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest

from server.cli import main
from server.reproduce.experiments import (
    FIG6_BETA_VALUES_MN,
    FIG6_LR_VALUES,
    build_grid,
    run_all,
)
from server.reproduce.figures import FIGURE_NAMES

# The module's fixture runs `reproduce` once for every test here (about 20 s).
pytestmark = pytest.mark.slow


REPEATS = 10  # as in the paper; the trends are claims about the mean over repeats
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
OUTPUT_FILES = ("results.json", "table1.csv", *FIGURE_NAMES, "report.md")


def run_cli(*argv: str) -> tuple[int, str, str]:
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            status = main(list(argv))
        except SystemExit as exc:  # argparse usage errors
            status = int(exc.code or 0)
    return status, stdout.getvalue(), stderr.getvalue()


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("reproduce") / "out"
    status, stdout, stderr = run_cli("reproduce", "--repeats", str(REPEATS), "--jobs", "2",
                                     "--out", str(out), "--json")
    return {"status": status, "stdout": stdout, "stderr": stderr, "out": out,
            "results": json.loads((out / "results.json").read_text()) if status == 0
            else None}


@pytest.fixture(scope="module")
def results(reproduction: dict[str, Any]) -> dict[str, Any]:
    assert reproduction["status"] == 0, reproduction["stderr"]
    return reproduction["results"]


def table1_row(results: dict[str, Any], strategy: str) -> dict[str, Any]:
    (row,) = [r for r in results["table1"] if r["strategy"] == strategy]
    return row


def fig6_row(results: dict[str, Any], l_r: float, beta_mN: float) -> dict[str, Any]:
    (row,) = [r for r in results["fig6"] if r["l_r"] == l_r and r["beta_mN"] == beta_mN]
    return row


def falls_within_spread(line: list[dict[str, Any]]) -> bool:
    """Mean force lower at the end than at the start, and any rise between neighbours
    small enough that their repeat ranges still overlap."""
    if not line[-1]["mean_force_mN"] < line[0]["mean_force_mN"]:
        return False
    return all(b["mean_force_mN"] <= a["mean_force_mN"] or b["min_force_mN"] <= a["max_force_mN"]
               for a, b in pairwise(line))


# --- files -------------------------------------------------------------------------


def test_writes_every_file_and_json_to_stdout(reproduction: dict[str, Any]) -> None:
    assert reproduction["status"] == 0, reproduction["stderr"]
    out: Path = reproduction["out"]
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUT_FILES)
    # --json prints exactly the object written to results.json.
    assert json.loads(reproduction["stdout"]) == reproduction["results"]
    # The progress bar went to stderr and reached the end.
    total = len(build_grid(REPEATS))
    assert f"{total}/{total} runs" in reproduction["stderr"]


def test_figures_are_valid_pngs(reproduction: dict[str, Any]) -> None:
    from matplotlib.image import imread

    for name in FIGURE_NAMES:
        path = reproduction["out"] / name
        assert path.read_bytes()[:8] == PNG_SIGNATURE, name
        height, width = imread(path).shape[:2]
        assert width >= 800 and height >= 500, (name, width, height)


def test_table1_csv_matches_results(reproduction: dict[str, Any],
                                    results: dict[str, Any]) -> None:
    with (reproduction["out"] / "table1.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["strategy"] for r in rows] == [r["strategy"] for r in results["table1"]]
    for row in rows:
        expected = table1_row(results, row["strategy"])
        for key in ("force_reduction_pct", "angle_range_pct", "mean_force_mN", "steps"):
            assert float(row[key]) == pytest.approx(expected[key], abs=1e-3)
    paper = {r["strategy"]: r for r in rows}
    assert float(paper["adaptive"]["paper_force_reduction_pct"]) == 64.2
    assert float(paper["airs"]["paper_angle_range_pct"]) == 26.2


def test_results_schema(results: dict[str, Any]) -> None:
    strategies = {r["strategy"] for r in results["table1"]}
    assert {"adaptive", "airs"} <= strategies
    for row in results["table1"]:
        assert isinstance(row["force_reduction_pct"], float)
        assert isinstance(row["angle_range_pct"], float)
        assert row["repeats"] == REPEATS
    grid = {(r["l_r"], r["beta_mN"]) for r in results["fig6"]}
    assert grid == {(l_r, b) for l_r in FIG6_LR_VALUES for b in FIG6_BETA_VALUES_MN}
    for row in results["fig6"]:
        assert row["min_force_mN"] <= row["mean_force_mN"] <= row["max_force_mN"]
        assert len(row["force_per_repeat_mN"]) == REPEATS
    assert results["meta"]["seeds"] == list(range(REPEATS))
    # Fig. 4 bands: one value per step, mean inside [min, max].
    band = results["fig4"]["strategies"]["adaptive"]["force_norm_mN"]
    assert len(band["mean"]) == len(band["min"]) == len(band["max"]) > 0
    assert all(lo <= m <= hi for lo, m, hi in zip(band["min"], band["mean"], band["max"],
                                                  strict=True))


def test_fig4_at_both_steps_repeats_fig4_at_the_paper_s_and_times_the_console_s(
        results: dict[str, Any]) -> None:
    """The 0.1 s runs of fig4_steps are Fig. 4's own runs again (same seeds): the same
    bands; the 10 ms runs cover the same 8 s in ten times the samples."""
    paper_step, console_step = results["fig4_steps"]["steps"]
    for strategy in ("fixed", "adaptive"):
        assert paper_step["configs"][strategy]["force_norm_mN"] == \
            results["fig4"]["strategies"][strategy]["force_norm_mN"]
    assert len(console_step["t_s"]) == 10 * len(paper_step["t_s"])
    assert console_step["t_s"][-1] == pytest.approx(paper_step["t_s"][-1] + 0.09)
    for step in (paper_step, console_step):
        assert set(step["configs"]) == {"fixed", "adaptive", "rcm-shift"}
        for stats in step["configs"].values():
            assert len(stats["recovery"]["recovery_s"]) == REPEATS
        # The fixed RCM never comes back below beta + c after the rotation.
        assert step["configs"]["fixed"]["recovery"]["recovery_s"] == [None] * REPEATS


def test_fig8_draws_the_tool_that_fig4_ran(results: dict[str, Any]) -> None:
    geometry = results["fig8"]["configs"]["rcm-shift"]
    steps = len(results["fig4"]["strategies"]["fixed"]["force_norm_mN"]["mean"])
    assert len(geometry["gimbal_a_mm"]) == len(geometry["tip_mm"]) == steps
    # The eye's rotation about x moves the trocar about 2 mm in -y.
    assert geometry["trocar_mm"][-1][1] < -1.5 < 0.0 == geometry["trocar_mm"][0][1]


def test_report_sets_twin_numbers_beside_the_papers(reproduction: dict[str, Any],
                                                    results: dict[str, Any]) -> None:
    text = (reproduction["out"] / "report.md").read_text()
    for name in FIGURE_NAMES:
        assert f"]({name})" in text
    for paper_number in ("151 mN", "427 mN", "64.2 %", "73.7 %", "26.2 %", "134 %"):
        assert paper_number in text
    for strategy in ("adaptive", "airs"):
        row = table1_row(results, strategy)
        assert f"{row['force_reduction_pct']:.1f}" in text
        assert f"{row['angle_range_pct']:.1f}" in text
    assert "assumptions.md" in text
    assert "## Where and why the twin differs from the paper" in text


def test_report_numbers_come_from_the_results(results: dict[str, Any],
                                              tmp_path: Path) -> None:
    """Change a number in the results object: the report follows it."""
    from server.reproduce.report import render_report

    changed = json.loads(json.dumps(results))
    adaptive = table1_row(changed, "adaptive")
    for key in ("force_reduction_pct", "force_reduction_min_pct", "force_reduction_max_pct"):
        adaptive[key] = 12.345
    changed["fig6_fixed"]["mean_force_mN"] = 9876.0
    changed["fig6_fixed"]["min_force_mN"] = changed["fig6_fixed"]["max_force_mN"] = 9876.0
    text = render_report(changed, tmp_path)
    assert "12.3 %" in text
    assert "9876 mN" in text


# --- the paper's relations -----------------------------------------------------------


def test_fig6_force_falls_as_lr_rises(results: dict[str, Any]) -> None:
    for beta in FIG6_BETA_VALUES_MN:
        line = [fig6_row(results, l_r, beta) for l_r in sorted(FIG6_LR_VALUES)]
        assert falls_within_spread(line), [round(r["mean_force_mN"]) for r in line]


def test_fig6_force_falls_as_beta_falls(results: dict[str, Any]) -> None:
    for l_r in FIG6_LR_VALUES:
        line = [fig6_row(results, l_r, beta) for beta in sorted(FIG6_BETA_VALUES_MN,
                                                                reverse=True)]
        assert falls_within_spread(line), [round(r["mean_force_mN"]) for r in line]


def test_airs_reduces_more_force_than_adaptive(results: dict[str, Any]) -> None:
    assert (table1_row(results, "airs")["force_reduction_pct"]
            > table1_row(results, "adaptive")["force_reduction_pct"])


def test_airs_keeps_less_angle_range_than_adaptive(results: dict[str, Any]) -> None:
    assert (table1_row(results, "airs")["angle_range_pct"]
            < table1_row(results, "adaptive")["angle_range_pct"])


def test_adaptive_reduces_force_by_more_than_40_pct(results: dict[str, Any]) -> None:
    assert table1_row(results, "adaptive")["force_reduction_pct"] > 40.0


def test_airs_keeps_under_half_the_angle_range(results: dict[str, Any]) -> None:
    assert table1_row(results, "airs")["angle_range_pct"] < 50.0


def test_adaptive_keeps_at_least_90_pct_of_the_angle_range(results: dict[str, Any]) -> None:
    assert table1_row(results, "adaptive")["angle_range_pct"] >= 90.0


def test_claims_in_results_agree_with_the_relations(results: dict[str, Any]) -> None:
    """report.md's yes/no column and these tests judge the same relations alike."""
    claims = {c["id"]: c["holds"] for c in results["claims"]}
    adaptive, airs = table1_row(results, "adaptive"), table1_row(results, "airs")
    assert claims["table1-airs-reduces-more"] == (
        airs["force_reduction_pct"] > adaptive["force_reduction_pct"])
    assert claims["table1-adaptive-reduction"] == (adaptive["force_reduction_pct"] > 40.0)
    assert claims["table1-airs-angle-range"] == (airs["angle_range_pct"] < 50.0)
    assert claims["table1-adaptive-angle-range"] == (adaptive["angle_range_pct"] >= 90.0)
    lr_lines = [[fig6_row(results, l_r, b) for l_r in sorted(FIG6_LR_VALUES)]
                for b in FIG6_BETA_VALUES_MN]
    assert claims["fig6-force-falls-with-lr"] == all(map(falls_within_spread, lr_lines))
    beta_lines = [[fig6_row(results, l_r, b) for b in sorted(FIG6_BETA_VALUES_MN, reverse=True)]
                  for l_r in FIG6_LR_VALUES]
    assert claims["fig6-force-falls-as-beta-falls"] == all(map(falls_within_spread,
                                                               beta_lines))


# --- determinism, parallelism, bad input ------------------------------------------


def test_fixed_seeds_give_the_same_numbers_serial_or_parallel() -> None:
    specs = [s for s in build_grid(2) if s.experiment == "fig4"
             or s.config in ("fixed", "l_r=4.0,beta_mN=0.0")]
    serial = run_all(specs, jobs=1)
    parallel = run_all(specs, jobs=2)
    assert [o.spec for o in serial] == specs == [o.spec for o in parallel]
    assert [o.metrics for o in serial] == [o.metrics for o in parallel]
    # Different seeds are different noise: the repeats are not copies of each other.
    fig4_adaptive = [o for o in serial if o.spec.experiment == "fig4"
                     and o.spec.config == "adaptive"]
    assert fig4_adaptive[0].metrics != fig4_adaptive[1].metrics


@pytest.mark.parametrize("argv, message", [
    (("--repeats", "0"), "--repeats must be a positive integer"),
    (("--jobs", "0"), "--jobs must be a positive integer"),
    (("--repeats", "two"), "invalid int value"),
])
def test_bad_arguments_exit_2_and_write_nothing(tmp_path: Path, argv: tuple[str, ...],
                                                message: str) -> None:
    out = tmp_path / "out"
    status, stdout, stderr = run_cli("reproduce", "--out", str(out), *argv)
    assert stdout == ""
    assert status == 2
    assert message in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_out_that_is_a_file_exits_2_and_leaves_it(tmp_path: Path) -> None:
    target = tmp_path / "results"
    target.write_text("keep me")
    status, _, stderr = run_cli("reproduce", "--repeats", "1", "--out", str(target))
    assert status == 2
    assert "is not a directory" in stderr
    assert target.read_text() == "keep me"
