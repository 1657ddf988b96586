"""Golden runs: the controller step and the twin give, bit for bit, the numbers they gave
when golden_runs.npz was recorded (support.golden, before the step was made cheaper).

Each of support.golden.RUNS (fixed, adaptive, airs both variants, rcm-shift; 0.1 s and
10 ms steps; the master-slave script with its eye rotation, the sweeps to the joint
bounds, slip, creep, a joint lag, the bound on |Delta kappa|, an undamped eye) is run
headless again, and every per-step quantity (force, q, theta, kappa's norm, the RCM
point, the trocar, the command, the module, ...) and the final W and b must hash to the
recorded SHA-256 over all steps: agreement is bitwise, for every quantity. A mismatch
reports the first recorded step (every STRIDE-th) where the values differ and by how
much. Each run is checked on both of controller.kernels's paths, the compiled (numba)
and numpy's.

The digests are this machine kind's: numpy picks its exp kernel and OpenBLAS its
matrix-vector kernel by CPU, and another pick rounds some last bits differently (in
the recorded code as in the new). On such a CPU, record the golden file there from the
commit that recorded it (python -m support.golden) before comparing a change.
"""

from __future__ import annotations

import numpy as np
import pytest
from support import golden
from support.golden import GoldenRun

from controller import kernels


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
    with np.load(golden.GOLDEN_PATH) as data:
        return dict(data)


def _where(run: GoldenRun, name: str, now: np.ndarray,
           recorded: dict[str, np.ndarray]) -> str:
    """Where and by how much a quantity left its golden values (at the strided steps)."""
    if name not in golden.STRIDED:
        return name
    then = recorded[f"{run.name}/{name}/strided"]
    now = golden.strided(now)
    if now.shape != then.shape:
        return f"{name}: shape {now.shape}, golden {then.shape}"
    differ = ~((now == then) | (np.isnan(now) & np.isnan(then)))
    if not differ.any():
        return f"{name}: differs between the recorded steps"
    row = int(np.argmax(differ.any(axis=1)))
    scale = np.maximum(np.abs(then), np.finfo(float).tiny)
    relative = float(np.nanmax(np.abs(now - then) / scale))
    return f"{name}: from recorded row {row} on, up to {relative:.1e} relative"


@pytest.mark.parametrize("choice", ["numba", "numpy"])
@pytest.mark.parametrize("run", golden.RUNS, ids=[run.name for run in golden.RUNS])
def test_run_matches_its_golden_bit_for_bit(run: GoldenRun, choice: str,
                                            recorded: dict[str, np.ndarray]) -> None:
    with kernels.using(choice):
        values = golden.trace(run)
    assert len(values["t_s"]) == int(recorded[f"{run.name}/steps"])
    changed = [_where(run, name, values[name], recorded)
               for name in (*golden.QUANTITIES, *golden.FINAL)
               if golden.digest(values[name]) != str(recorded[f"{run.name}/{name}/sha256"])]
    assert not changed, changed
    assert np.array_equal(values["bias"], recorded[f"{run.name}/bias/values"])
