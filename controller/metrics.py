"""Run metrics (defined in docs/assumptions.md), computed from a run's samples.

Forces are the sensor's |tau| (what the paper plots), in mN. Angle ranges are
max - min over the run, in rad; relative metrics (force reduction, angle range in
percent of the fixed strategy's) need the fixed run of the same scenario and seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.scenario import Scenario
from controller.simulation import Sample


def run_metrics(samples: Sequence[Sample], after_s: float | None = None,
                recover_below_mN: float | None = None) -> dict[str, Any]:
    """Absolute metrics of one run. after_s: also report how the force recovers after
    that time (the end of an eye rotation; `recovery_metrics`)."""
    if not samples:
        raise ValueError("a run with no samples has no metrics")
    # The RCM error is known only to the twin; a robot's samples leave it None.
    return column_metrics(
        np.array([s.tau_norm_mN for s in samples]), np.array([s.theta_rad for s in samples]),
        np.array([s.t_s for s in samples]),
        np.array([s.rcm_error_mm for s in samples if s.rcm_error_mm is not None]),
        {"learning_steps": int(sum(s.learning for s in samples)),
         "robot_caused_steps": int(sum(s.module == "robot-caused" for s in samples)),
         "human_caused_steps": int(sum(s.module == "human-caused" for s in samples)),
         "rcm_shift_steps": int(sum(s.module == "rcm-shift" for s in samples))},
        after_s, recover_below_mN)


def column_metrics(force_mN: np.ndarray, theta_rad: np.ndarray, t_s: np.ndarray,
                   rcm_error_mm: np.ndarray, counts: dict[str, int],
                   after_s: float | None = None,
                   recover_below_mN: float | None = None) -> dict[str, Any]:
    """`run_metrics` from a run's columns (a session's recorder keeps them, so that its
    metrics need no pass over the samples): |tau| (mN), theta (n x 2, rad) and t (s)
    of every sample, the known RCM errors (mm), and the counts of learning,
    robot-caused and human-caused steps. after_s and recover_below_mN: see
    `recovery_metrics`."""
    out: dict[str, Any] = {
        "steps": len(force_mN),
        "duration_s": float(t_s[-1] + (t_s[1] - t_s[0] if len(t_s) > 1 else 0.0)),
        "mean_force_mN": float(force_mN.mean()),
        "peak_force_mN": float(force_mN.max()),
        "theta1_range_rad": float(np.ptp(theta_rad[:, 0])),
        "theta2_range_rad": float(np.ptp(theta_rad[:, 1])),
        "mean_rcm_error_mm": float(np.mean(rcm_error_mm)) if len(rcm_error_mm) else None,
        "max_rcm_error_mm": float(np.max(rcm_error_mm)) if len(rcm_error_mm) else None,
        **counts,
    }
    if after_s is not None:
        out.update(recovery_metrics(force_mN, t_s, after_s, recover_below_mN))
    return out


def recovery_metrics(force_mN: np.ndarray, t_s: np.ndarray, end_s: float,
                     recover_below_mN: float | None = None) -> dict[str, Any]:
    """How the force recovers after an eye rotation that ended at end_s: |tau| at the
    first sample at or after the end and one and two steps later, the peak after the
    end, and (given the threshold beta + c) the steps and seconds from the end's sample
    until |tau| <= the threshold. A value the run does not reach is None, and
    `recovery_note` says why: never a silent 0."""
    at_end = np.flatnonzero(t_s >= end_s - 1e-9)
    late = force_mN[t_s > end_s + 1e-9]
    out: dict[str, Any] = {"peak_force_after_mN": float(late.max()) if len(late) else None}
    e = int(at_end[0]) if len(at_end) else None
    for name, offset in (("force_at_rotation_end_mN", 0), ("force_1_step_after_mN", 1),
                         ("force_2_steps_after_mN", 2)):
        out[name] = None if e is None or e + offset >= len(force_mN) else \
            float(force_mN[e + offset])
    if recover_below_mN is not None:
        out["recovery_threshold_mN"] = float(recover_below_mN)
        below = [] if e is None else np.flatnonzero(force_mN[e:] <= recover_below_mN)
        n = int(below[0]) if len(below) else None
        out["recovery_steps"] = n
        out["recovery_s"] = None if n is None or e is None else float(t_s[e + n] - t_s[e])
    if e is None:
        out["recovery_note"] = (f"the run ends at {float(t_s[-1]):g} s, before the eye "
                                f"rotation's end at {end_s:g} s")
    elif recover_below_mN is not None and out["recovery_steps"] is None:
        out["recovery_note"] = (f"|tau| stays above {recover_below_mN:g} mN to the end of "
                                "the run")
    return out


def first_event_end_s(scenario: Scenario) -> float | None:
    """End of the scenario's first eye rotation (what `peak_force_after_mN` counts from,
    as `rcm-console run` reports it)."""
    if not scenario.events:
        return None
    return scenario.events[0].start_s + scenario.events[0].duration_s


def summary_metrics(scenario: Scenario, strategy: str, seed: int,
                    samples: Sequence[Sample]) -> dict[str, Any]:
    """A run's metrics as `rcm-console run` prints them: what ran, then `run_metrics`
    with the recovery after the first eye rotation, to |tau| <= beta + c."""
    return {"scenario": scenario.name, "strategy": strategy, "seed": seed,
            **run_metrics(samples, first_event_end_s(scenario),
                          recovery_threshold_mN(scenario))}


def recovery_threshold_mN(scenario: Scenario) -> float:
    """What the force must come back to after the eye rotation: the scenario's beta + c
    (above it the human-caused module acts)."""
    return scenario.controller.beta_mN + scenario.controller.c_mN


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
