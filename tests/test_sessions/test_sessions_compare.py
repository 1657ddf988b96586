"""The comparison's traces (`sessions.compare`): thinning keeps at most the points asked
for and every bucket's extremes of |tau|; |tau| read without decoding equals the decoded
one; a re-run's beta lines are the held values."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from support.sessions import hand_driven_session

from sessions.compare import TRACE_COLUMNS, rerun_traces, session_traces, thinned_indices
from sessions.params_timeline import ParamsTimeline
from sessions.reader import load_session
from sessions.resim import resimulate
from sessions.streamed import StreamedSession


def test_thinning_keeps_the_ends_and_every_buckets_extremes() -> None:
    rng = np.random.default_rng(3)
    norm = rng.random(200_000)
    norm[123_457] = 50.0  # one sample's peak
    norm[7] = -1.0
    kept = thinned_indices(norm, 2000)
    assert len(kept) <= 2000 and np.all(np.diff(kept) > 0)
    assert kept[0] == 0 and kept[-1] == len(norm) - 1
    assert 123_457 in kept and 7 in kept
    edges = np.linspace(0, len(norm), 1000, dtype=np.int64)
    for lo, hi in itertools.pairwise(edges.tolist()):
        inside = norm[kept[(kept >= lo) & (kept < hi)]]
        assert inside.max() == norm[lo:hi].max() and inside.min() == norm[lo:hi].min()


def test_a_short_run_is_kept_whole() -> None:
    assert thinned_indices(np.ones(50), 2000).tolist() == list(range(50))
    with pytest.raises(ValueError, match="at least 4"):
        thinned_indices(np.ones(50), 3)


def test_session_traces_read_the_norms_without_decoding(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    samples, _ = hand_driven_session(path, steps=60)
    session = StreamedSession.open(path)
    try:
        assert session.sample_norm_mN.tolist() == [s.tau_norm_mN for s in samples]
        assert session.samples_at([0, 5, 59]) == [samples[i].to_dict() for i in (0, 5, 59)]
    finally:
        session.close()
    traces = session_traces(path, max_points=10)
    assert traces["samples"] == 60 and traces["points"] <= 10
    assert set(traces["columns"]) == set(TRACE_COLUMNS)
    assert max(traces["columns"]["norm"]) == max(s.tau_norm_mN for s in samples)


def test_a_reruns_beta_is_the_held_one(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    hand_driven_session(path, steps=60)
    session = load_session(path)
    timeline = ParamsTimeline(session.metadata, session.events, session.event_positions)
    assert [timeline[i]["beta_mN"] for i in (9, 10)] == [100.0, 60.0]  # changed at 10
    held = rerun_traces(resimulate(session, None, ["beta_mN=20"]), timeline)
    assert set(held["columns"]["beta"]) == {20.0}
    assert set(held["columns"]["betaC"]) == {120.0}
    same = rerun_traces(resimulate(session), timeline)
    assert same["columns"]["beta"][:10] == [100.0] * 10 and same["columns"]["beta"][10] == 60.0
