"""Two runs side by side, for the console's comparison page: each run's traces thinned
to a bounded number of points, and what one run's metrics are relative to the other's.

`session_traces(path)` reads a recorded session (one pass for the index and |tau|, one
that decodes only the kept samples); `rerun_traces(result, timeline)` thins a
re-simulation's re-run, with the values the re-run held; `relative_to(metrics,
reference)` is the paper's force reduction and angle range of one run against another.
Why the thinning keeps each bucket's lowest and highest |tau|: docs/modules.md.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.metrics import relative_metrics
from sessions.params_timeline import ParamsTimeline
from sessions.resim import ResimResult
from sessions.streamed import StreamedSession

# A run's traces on the comparison page: at most this many points (a 1 kHz session of
# 200 s has 200 000 samples).
MAX_COMPARE_POINTS = 2000
# The columns of a run's traces, named as the page's live traces name them.
TRACE_COLUMNS = ("t", "norm", "beta", "betaC", "a", "b", "c", "q1", "q2", "q3", "q4", "q5",
                 "th1", "th2")


def thinned_indices(norm_mN: np.ndarray, max_points: int = MAX_COMPARE_POINTS) -> np.ndarray:
    """At most max_points sample indices, in order: the first and last sample and, in
    each of max_points // 2 - 1 equal buckets, the samples of the lowest and highest
    |tau| (so that no force peak is thinned away). All of them for a short run."""
    n = len(norm_mN)
    if max_points < 4:
        raise ValueError(f"max_points must be at least 4, got {max_points}")
    if n <= max_points:
        return np.arange(n)
    edges = np.linspace(0, n, max_points // 2, dtype=np.int64)
    kept = [0, n - 1]
    for lo, hi in itertools.pairwise(edges.tolist()):
        if hi > lo:
            bucket = norm_mN[lo:hi]
            kept += [lo + int(np.argmin(bucket)), lo + int(np.argmax(bucket))]
    return np.unique(np.array(kept, dtype=np.int64))


def trace_row(sample: dict[str, Any], params: dict[str, Any]) -> dict[str, Any]:
    """One sample (`Sample.to_dict()`) as a row of TRACE_COLUMNS, with the controller
    parameters in force at it (the beta and beta + c lines)."""
    force = sample["force_mN"]
    beta = params.get("beta_mN")
    return {"t": sample["t_s"], "norm": force["norm"], "beta": beta,
            "betaC": None if beta is None else beta + params.get("c_mN", 0.0),
            "a": force["a"], "b": force["b"], "c": force["c"],
            **{f"q{k + 1}": sample["q_mm"][k] for k in range(5)},
            "th1": sample["theta_rad"][0], "th2": sample["theta_rad"][1]}


def columns(rows: Sequence[dict[str, Any]]) -> dict[str, list[Any]]:
    return {key: [row[key] for row in rows] for key in TRACE_COLUMNS}


def _traces(indices: np.ndarray, samples: Sequence[dict[str, Any]],
            params_at: Callable[[int], dict[str, Any]], total: int) -> dict[str, Any]:
    rows = [trace_row(s, params_at(int(i))) for i, s in zip(indices, samples, strict=True)]
    return {"columns": columns(rows), "points": len(rows), "samples": total}


def session_traces(path: str | Path, max_points: int = MAX_COMPARE_POINTS) -> dict[str, Any]:
    """A recorded session's traces, thinned: {columns (TRACE_COLUMNS), points, samples}.
    SessionError for a file that is not a readable session. Seconds for a long session:
    call it off the event loop."""
    session = StreamedSession.open(path)
    try:
        timeline = ParamsTimeline(session.metadata, session.events, session.event_positions)
        indices = thinned_indices(session.sample_norm_mN, max_points)
        samples = session.samples_at(indices)
    finally:
        session.close()
    return _traces(indices, samples, timeline.__getitem__, len(session))


def rerun_traces(result: ResimResult, recorded: ParamsTimeline,
                 max_points: int = MAX_COMPARE_POINTS) -> dict[str, Any]:
    """The re-run of a re-simulation, thinned as `session_traces` thins a recording, one
    point per recorded sample; its beta lines are the recorded ones (`recorded`, the
    session's timeline) with the values the re-run held for the whole run in their
    place."""
    rerun = [result.rerun[i] for i in result.rerun_for_original]
    indices = thinned_indices(np.array([s.tau_norm_mN for s in rerun], dtype=float),
                              max_points)
    held = {k: v for k, v in result.changes.items() if k in ("beta_mN", "c_mN")}

    def params_at(index: int) -> dict[str, Any]:
        return {**recorded[index], **held}

    return _traces(indices, [rerun[int(i)].to_dict() for i in indices], params_at,
                   len(rerun))


def relative_to(metrics: dict[str, Any] | None,
                reference: dict[str, Any] | None) -> dict[str, float] | None:
    """Force reduction and angle range (percent) of a run against the reference run
    (`controller.metrics.relative_metrics`, the paper's against the fixed strategy);
    None when either has no metrics or the reference's mean |tau| is 0."""
    if not metrics or not reference or not reference.get("mean_force_mN"):
        return None
    out = relative_metrics(metrics, reference)
    return {k: (v if np.isfinite(v) else None) for k, v in out.items()}  # type: ignore[misc]
