"""server.reproduce.sweep and `rcm-console sweep`: the grid's runs, one table row each
with every swept value and metric, the same on one process or two, and one line with
exit status 2 for a bad grid."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from server.cli import main
from server.reproduce.backends import local_runner
from server.reproduce.experiments import chunk_size
from server.reproduce.sweep import (
    Axis,
    SweepError,
    parse_grid,
    parse_seeds,
    parse_strategies,
    run_sweep,
    summarise,
    sweep_specs,
    write_sweep,
)

SCENARIO = "phantom-master-slave"
AXES = [Axis("eye.slip_force_mN", (800.0, 2000.0)),
        Axis("controller.thetadot_max_rad_s", (0.2, 0.3))]


def test_a_grid_reads_lists_and_ranges() -> None:
    assert parse_grid("eye.slip_force_mN=800,1250,2000").values == (800, 1250, 2000)
    assert parse_grid("thetadot_max_rad_s=0.1:0.5:5").values == pytest.approx(
        (0.1, 0.2, 0.3, 0.4, 0.5))
    assert parse_grid('strategy="fixed",airs').values == ("fixed", "airs")
    assert parse_seeds("0-4") == (0, 1, 2, 3, 4) and parse_seeds("3,7") == (3, 7)
    assert parse_strategies("fixed,adaptive") == ("fixed", "adaptive")
    for bad in ("no_equals", "k=", "k=0:1:0", "k=a:b:c"):
        with pytest.raises(SweepError):
            parse_grid(bad)
    with pytest.raises(SweepError):
        parse_seeds("-1-3")
    with pytest.raises(SweepError, match="unknown strategy 'magic'"):
        parse_strategies("fixed,magic")


def test_a_grid_of_strings_loads_each_value() -> None:
    """Found sweeping the human-caused mode: a string value was quoted twice (its repr
    around the TOML quotes), and no scenario loaded."""
    axis = parse_grid("controller.human_caused_mode=paper,rcm-shift")
    specs = sweep_specs(SCENARIO, [axis], (0,), ("adaptive",))
    assert [s.overrides for s in specs] == [('controller.human_caused_mode="paper"',),
                                            ('controller.human_caused_mode="rcm-shift"',)]


def test_every_combination_is_one_row_with_its_values_and_metrics() -> None:
    table = run_sweep(SCENARIO, AXES, (0, 1), ("fixed", "adaptive"), local_runner(1))
    assert len(table) == 2 * 2 * 2 * 2
    combos = {(r["strategy"], r["seed"], r["eye.slip_force_mN"],
               r["controller.thetadot_max_rad_s"]) for r in table}
    assert len(combos) == len(table)
    for row in table:
        assert row["steps"] == 80 and row["scenario"] == SCENARIO
        assert {"mean_force_mN", "peak_force_after_mN", "force_2_steps_after_mN",
                "recovery_steps", "recovery_s"} <= set(row)
    # The swept values took effect: the fixed RCM's force stays at the slip force.
    fixed = [r for r in table if r["strategy"] == "fixed"]
    for row in fixed:
        assert row["peak_force_mN"] == pytest.approx(row["eye.slip_force_mN"], rel=0.05)
    summary = summarise(table, AXES)
    assert len(summary) == 2 * 2 * 2 and all(entry["runs"] == 2 for entry in summary)
    entry = summary[0]
    assert entry["mean_force_mN"]["min"] <= entry["mean_force_mN"]["mean"] \
        <= entry["mean_force_mN"]["max"]


def test_two_processes_give_the_rows_of_one() -> None:
    one = run_sweep(SCENARIO, AXES[:1], (0, 1), ("adaptive",), local_runner(1))
    two = run_sweep(SCENARIO, AXES[:1], (0, 1), ("adaptive",), local_runner(2))
    assert json.dumps(one) == json.dumps(two)


def test_a_grid_run_in_chunks_gives_the_rows_of_one_process_and_counts_every_run() -> None:
    """Local workers take several runs a task (experiments.chunk_size): the rows come
    back in grid order all the same, and the progress reaches every run once."""
    seeds, strategies = (0, 1, 2, 3), ("fixed", "adaptive")
    total = 2 * 2 * len(seeds) * len(strategies)
    assert chunk_size(total, 2) > 1
    one = run_sweep(SCENARIO, AXES, seeds, strategies, local_runner(1))
    calls: list[tuple[int, int]] = []
    two = run_sweep(SCENARIO, AXES, seeds, strategies, local_runner(2),
                    lambda done, total: calls.append((done, total)))
    assert json.dumps(one) == json.dumps(two)
    done = [d for d, _ in calls]
    assert done == sorted(set(done)) and done[-1] == total
    assert all(t == total for _, t in calls)


def test_the_command_writes_the_table_the_summary_and_a_heatmap(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture
                                                                ) -> None:
    out = tmp_path / "sweep"
    status = main(["sweep", "--scenario", SCENARIO, "--grid", "eye.slip_force_mN=800,2000",
                   "--grid", "thetadot_max_rad_s=0.2:0.3:2", "--seeds", "0-1",
                   "--strategy", "fixed,adaptive", "--out", str(out), "--jobs", "1",
                   "--plot", "force_2_steps_after_mN:eye.slip_force_mN,thetadot_max_rad_s"])
    assert status == 0, capsys.readouterr().err
    with open(out / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16
    assert {"eye.slip_force_mN", "thetadot_max_rad_s", "recovery_steps"} <= set(rows[0])
    parquet = pq.read_table(out / "runs.parquet")
    assert parquet.column_names == list(rows[0])
    assert [{k: "" if v is None else str(v) for k, v in row.items()}
            for row in parquet.to_pylist()] == rows
    assert parquet.schema.field("seed").type == pa.int64()
    assert parquet.schema.field("mean_force_mN").type == pa.float64()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 16 and len(summary["combinations"]) == 8
    heatmap = out / "force_2_steps_after_mN__eye.slip_force_mN__thetadot_max_rad_s.png"
    assert heatmap.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_parquet_table_holds_the_rows_with_typed_columns_and_nulls(tmp_path: Path
                                                                       ) -> None:
    table = [{"strategy": "fixed", "seed": 0, "beta_mN": 50, "force_mN": 1.5,
              "recovery_steps": None, "note": "never"},
             {"strategy": "adaptive", "seed": 1, "beta_mN": 100.0, "force_mN": 2.0,
              "recovery_steps": 3}]
    write_sweep(tmp_path, table, [Axis("beta_mN", (50, 100.0))], {}, 0.0)
    parquet = pq.read_table(tmp_path / "runs.parquet")
    assert parquet.to_pylist() == [{**table[0]}, {**table[1], "note": None}]
    types = {field.name: field.type for field in parquet.schema}
    assert types == {"strategy": pa.string(), "seed": pa.int64(), "beta_mN": pa.float64(),
                     "force_mN": pa.float64(), "recovery_steps": pa.int64(),
                     "note": pa.string()}


@pytest.mark.parametrize(("args", "message"), [
    (["--grid", "eye.no_such_key=1,2"], "unknown key 'eye.no_such_key'"),
    (["--grid", "beta_mN=-5,5"], "beta_mN must be in"),
    (["--grid", "beta_mN=1:2:0"], "n must be >= 1"),
    (["--seeds", "x"], "--seeds 'x'"),
    (["--strategy", "magic"], "unknown strategy 'magic'"),
    (["--grid", "beta_mN=1,2", "--plot", "peak_force_mN:beta_mN"], "--plot"),
    (["--backend", "dask"], "--backend dask needs --scheduler"),
    (["--backend", "spark"], "--backend 'spark': choose from local, dask"),
    (["--scheduler", "tcp://127.0.0.1:8786"], "--scheduler is for --backend dask"),
    (["--backend", "dask", "--scheduler", "127.0.0.1"], "must look like tcp://HOST:PORT"),
    (["--backend", "dask", "--scheduler", "tcp://h:port"], "must look like tcp://HOST:PORT"),
])
def test_a_bad_sweep_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture,
                                           args: list[str], message: str) -> None:
    status = main(["sweep", "--scenario", SCENARIO, "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    assert status == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()
