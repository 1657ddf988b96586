"""server.reproduce.backends: a sweep on a Dask cluster (a LocalCluster of two worker
processes on 127.0.0.1) gives the rows of the local processes, floats bit for bit, in
grid order; `--backend dask` without dask installed exits 2 with one line."""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from dask.distributed import LocalCluster

from server.cli import main
from server.reproduce.backends import open_backend
from server.reproduce.sweep import Axis, run_sweep

SCENARIO = "phantom-master-slave"
GRID = ["--grid", "eye.slip_force_mN=800,2000", "--seeds", "0-1",
        "--strategy", "fixed,adaptive"]


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """A scheduler and two single-threaded worker processes; its address."""
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_the_cluster_gives_the_rows_of_the_local_processes(scheduler: str) -> None:
    axes = [Axis("eye.slip_force_mN", (800.0, 2000.0))]
    with open_backend("local", 1, None) as local:
        expected = run_sweep(SCENARIO, axes, (0, 1), ("fixed", "adaptive"), local)
    done: list[tuple[int, int]] = []
    with open_backend("dask", 1, scheduler) as cluster:
        table = run_sweep(SCENARIO, axes, (0, 1), ("fixed", "adaptive"), cluster,
                          lambda d, total: done.append((d, total)))
    assert len(table) == 8 and table == expected
    assert done == [(d, 8) for d in range(1, 9)]


def test_the_command_on_the_cluster_writes_the_local_table(scheduler: str,
                                                           tmp_path: Path,
                                                           capsys: pytest.CaptureFixture
                                                           ) -> None:
    tables = []
    for name, backend in (("local", ["--jobs", "1"]),
                          ("dask", ["--backend", "dask", "--scheduler", scheduler])):
        status = main(["sweep", "--scenario", SCENARIO, *GRID, "--out",
                       str(tmp_path / name), *backend])
        assert status == 0, capsys.readouterr().err
        with open(tmp_path / name / "runs.csv", newline="") as f:
            tables.append(list(csv.DictReader(f)))
    assert len(tables[0]) == 8 and tables[1] == tables[0]
    assert f"on the Dask cluster at {scheduler}" in capsys.readouterr().out


def test_dask_not_installed_exits_2_with_one_line(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # None in sys.modules makes `import dask.distributed` fail as if it were missing.
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    status = main(["sweep", "--scenario", SCENARIO, "--backend", "dask",
                   "--scheduler", "tcp://127.0.0.1:8786", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert status == 2 and "pip install 'rcm-console[cluster]'" in err \
        and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()
