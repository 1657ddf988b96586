"""Run metrics (defined in docs/assumptions.md), computed from a run's samples.

Forces are the sensor's |tau| (what the paper plots), in mN. Angle ranges are
max - min over the run, in rad; relative metrics (force reduction, angle range in
percent of the fixed strategy's) need the fixed run of the same scenario and seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.simulation import Sample


def run_metrics(samples: Sequence[Sample], after_s: float | None = None) -> dict[str, Any]:
    """Absolute metrics of one run. after_s: also report the peak force strictly after
    that time (for example the end of an eye rotation)."""
    if not samples:
        raise ValueError("a run with no samples has no metrics")
    force = np.array([s.tau_norm_mN for s in samples])
    theta = np.array([s.theta_rad for s in samples])
    # The RCM error is known only to the twin; a robot's samples leave it None.
    errors = [s.rcm_error_mm for s in samples if s.rcm_error_mm is not None]
    out: dict[str, Any] = {
        "steps": len(samples),
        "duration_s": samples[-1].t_s + (samples[1].t_s - samples[0].t_s
                                          if len(samples) > 1 else 0.0),
        "mean_force_mN": float(force.mean()),
        "peak_force_mN": float(force.max()),
        "theta1_range_rad": float(np.ptp(theta[:, 0])),
        "theta2_range_rad": float(np.ptp(theta[:, 1])),
        "mean_rcm_error_mm": float(np.mean(errors)) if errors else None,
        "max_rcm_error_mm": float(np.max(errors)) if errors else None,
        "learning_steps": int(sum(s.learning for s in samples)),
        "robot_caused_steps": int(sum(s.module == "robot-caused" for s in samples)),
        "human_caused_steps": int(sum(s.module == "human-caused" for s in samples)),
    }
    if after_s is not None:
        late = [s.tau_norm_mN for s in samples if s.t_s > after_s + 1e-9]
        out["peak_force_after_mN"] = float(max(late)) if late else 0.0
    return out


def relative_metrics(strategy_metrics: dict[str, Any],
                     fixed_metrics: dict[str, Any]) -> dict[str, float]:
    """Force reduction and angle range relative to the fixed strategy, in percent.

    angle_range_pct is the mean over the two angles that move in the fixed run.
    """
    reduction = 100.0 * (1.0 - strategy_metrics["mean_force_mN"] / fixed_metrics["mean_force_mN"])
    ratios = [strategy_metrics[k] / fixed_metrics[k]
              for k in ("theta1_range_rad", "theta2_range_rad") if fixed_metrics[k] > 1e-9]
    return {"force_reduction_pct": float(reduction),
            "angle_range_pct": float(100.0 * np.mean(ratios)) if ratios else float("nan")}
