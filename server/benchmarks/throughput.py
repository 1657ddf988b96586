"""A sweep's throughput, as `rcm-console bench` measures it: a small fixed sweep (the
Fig. 6 grid of phantom-sweep, adaptive, l_r x beta x 2 seeds: 40 runs) through the
sweep machinery of `rcm-console sweep` (server.reproduce.sweep) on `jobs` local worker
processes, the pool's start included; runs per wall second."""

from __future__ import annotations

import time
from typing import Any

from server.reproduce.backends import local_runner
from server.reproduce.sweep import Axis, run_specs, sweep_specs

SWEEP_SCENARIO = "phantom-sweep"
SWEEP_AXES = (Axis("controller.l_r", (1.0, 2.0, 3.0, 4.0)),
              Axis("controller.beta_mN", (0.0, 50.0, 100.0, 150.0, 200.0)))
SWEEP_SEEDS = (0, 1)
SWEEP_STRATEGIES = ("adaptive",)


def sweep_throughput(jobs: int) -> dict[str, Any]:
    """The fixed sweep on `jobs` processes: sweep_runs, sweep_jobs, sweep_seconds and
    sweep_runs_per_s."""
    specs = sweep_specs(SWEEP_SCENARIO, SWEEP_AXES, SWEEP_SEEDS, SWEEP_STRATEGIES)
    started = time.perf_counter()
    table = run_specs(specs, SWEEP_AXES, local_runner(jobs))
    elapsed_s = time.perf_counter() - started
    return {"sweep_runs": len(table), "sweep_jobs": jobs, "sweep_seconds": elapsed_s,
            "sweep_runs_per_s": len(table) / elapsed_s}
