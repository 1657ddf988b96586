"""A session streamed from its file reads back exactly what `load_session` reads, block by
block and at any stride; it holds a fraction of the memory; and the player built on it
windows its traces as before, survives its file going bad and opens one session at a
time."""

from __future__ import annotations

import threading
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.sessions import hand_driven_session, scripted_session

from controller.scenario import Scenario, load_scenario
from controller.simulation import Simulation, run_scenario
from sessions import replay, streamed
from sessions.player import MAX_TRACE_POINTS, ConsolePlayer, PlayerError, trace_start
from sessions.reader import SessionError, load_session
from sessions.recording import SessionWriter, session_metadata
from sessions.streamed import StreamedSession


class _NoWorker:
    """The player's re-simulation process, not needed here."""

    def warm(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_samples_events_and_times_equal_the_loaded_session(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    monkeypatch.setattr(streamed, "BLOCK_SAMPLES", 7)
    monkeypatch.setattr(streamed, "CACHED_BLOCKS", 2)
    path = tmp_path / "hand.mcap"
    hand_driven_session(path)
    loaded = load_session(path)
    session = StreamedSession.open(path)
    try:
        n = len(loaded.samples)
        assert len(session) == n
        assert session.sample_times_s.tolist() == loaded.sample_times_s
        assert session.sample_t_s.tolist() == [s["t_s"] for s in loaded.samples]
        assert [session.module_names[m] for m in session.sample_module] == \
            [s["module"] for s in loaded.samples]
        assert session.events == loaded.events and session.event_times_s == loaded.event_times_s
        # An event applies from the number of samples recorded before it.
        positions = [sum(1 for kind, _ in loaded.order[:k] if kind == "sample")
                     for k, (kind, _) in enumerate(loaded.order) if kind == "event"]
        assert session.event_positions == positions
        for start, stop, stride in ((0, n, 1), (3, 40, 3), (5, 6, 1), (0, n, 7),
                                    (13, n, 5), (n - 2, n + 10, 1), (10, 10, 1)):
            assert session.samples(start, stop, stride) == loaded.samples[start:stop:stride]
        for index in (n - 1, 0, 20, 6, 7):  # out of order, over the two cached blocks
            assert session.sample(index) == loaded.samples[index]
        for time_s in (-1.0, 0.0, *loaded.sample_times_s[::9], 1e9):
            assert session.index_at(time_s) == loaded.index_at(time_s)
    finally:
        session.close()


def _peak_mb(read: Callable[[], object]) -> float:
    tracemalloc.start()
    try:
        kept = read()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    del kept
    return peak / 1e6


def _replay_end_to_end(path: Path) -> StreamedSession:
    session = StreamedSession.open(path)
    for start in range(0, len(session), 100):
        session.samples(start, start + 100)
    session.close()
    return session


@pytest.mark.slow
def test_its_memory_stays_flat_as_the_session_grows(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # Fewer cached blocks than either session has, so that both fill the cache.
    monkeypatch.setattr(streamed, "CACHED_BLOCKS", 4)
    peaks = {}
    for n in (5000, 20000):
        path = tmp_path / f"long-{n}.mcap"
        _write(path, [0.01 * k for k in range(n)])
        peaks[n] = (_peak_mb(lambda p=path: load_session(p)),
                    _peak_mb(lambda p=path: _replay_end_to_end(p)))
    print("\npeak memory (MB), load_session vs streamed replay: " + ", ".join(
        f"{n} samples {a:.1f} vs {b:.1f}" for n, (a, b) in peaks.items()))
    (load_small, stream_small), (load_large, stream_large) = peaks[5000], peaks[20000]
    assert load_large > 3 * load_small  # loading grows with the session
    assert stream_large < 1.5 * stream_small  # streaming holds its blocks and the index
    assert stream_large < load_large / 4


def _metadata(scenario: Scenario) -> dict[str, Any]:
    return session_metadata(scenario, Simulation.from_scenario(scenario).params, 0)


def _write(path: Path, t_s: list[float]) -> list[dict]:
    """A session whose samples have the twin times t_s (one recorded run's samples,
    renumbered), for windows across resets and thinning."""
    scenario = load_scenario("phantom-master-slave")
    base = [s.to_dict() for s in run_scenario(scenario, "adaptive")[:50]]
    samples = [{**base[i % len(base)], "step": i, "t_s": t} for i, t in enumerate(t_s)]
    writer = SessionWriter(path, _metadata(scenario))
    for i, sample in enumerate(samples):
        writer.write_sample(sample, 10**9 + i * 10**6)
    writer.finish()
    return samples


def _reference_window(t_s: list[float], until: int, window_s: float) -> int:
    """The trace window as the player computed it over samples in memory."""
    first = until
    while first > 0 and t_s[first - 1] <= t_s[first] and t_s[until] - t_s[first - 1] <= window_s:
        first -= 1
    return first


def test_the_trace_window_stops_at_a_reset_and_keeps_the_newest_sample(tmp_path: Path) -> None:
    t_s = [round(0.01 * k, 2) for k in range(3000)] + [round(0.01 * k, 2) for k in range(9000)]
    t = np.array(t_s)
    resets = np.nonzero(np.diff(t) < 0)[0]
    for until in (0, 1, 1999, 2999, 3000, 3001, 3500, 5000, 11999):
        for window in (0.5, 5.0, 20.0, 1e6):
            assert trace_start(t, resets, until, window) == _reference_window(t_s, until, window)

    path = tmp_path / "reset.mcap"
    samples = _write(path, t_s)
    player = ConsolePlayer(tmp_path, worker=_NoWorker())  # type: ignore[arg-type]
    try:
        player.start(path.stem)
        for until in (2999, 3005, 11999):
            columns = player.trace(until)["columns"]
            first = _reference_window(t_s, until, 20.0)
            stride = max(1, -(-(until - first + 1) // MAX_TRACE_POINTS))
            expected = list(range(until, first - 1, -stride))[::-1]
            assert columns["t"] == [samples[i]["t_s"] for i in expected]
            assert columns["t"][-1] == samples[until]["t_s"] and len(columns["t"]) <= 4000
    finally:
        player.close()


def test_a_file_that_goes_bad_during_the_replay_ends_it_with_a_reason(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(streamed, "BLOCK_SAMPLES", 8)  # the end is read after the damage
    path = tmp_path / "run.mcap"
    scripted_session(path)
    player = ConsolePlayer(tmp_path, worker=_NoWorker())  # type: ignore[arg-type]
    try:
        player.start("run")
        assert player.current() is not None
        # Overwritten in place (the player's open file sees it): the data section's middle.
        size = path.stat().st_size
        with open(path, "r+b") as file:
            file.seek(size // 3)
            file.write(b"\0" * (size // 3))
        player.seek(player.state()["timeline_end_s"])
        assert player.current() is None  # the stream shows the live twin again
        state = player.state()
        assert not state["active"] and "stopped" in state["error"], state
        assert player.frame() is None
    finally:
        player.close()


def test_one_session_is_opened_at_a_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("a", "b"):
        scripted_session(tmp_path / f"{name}.mcap")
    opening, release = threading.Event(), threading.Event()
    real_open = StreamedSession.open

    def slow_open(path: Path) -> StreamedSession:
        opening.set()
        release.wait(10)
        return real_open(path)

    monkeypatch.setattr(StreamedSession, "open", staticmethod(slow_open))
    player = ConsolePlayer(tmp_path, worker=_NoWorker())  # type: ignore[arg-type]
    first = threading.Thread(target=player.start, args=("a",))
    first.start()
    try:
        assert opening.wait(10)
        with pytest.raises(PlayerError, match="being opened"):
            player.start("b")
    finally:
        release.set()
        first.join(10)
    try:
        assert player.state()["session"] == "a"
        player.start("b")  # and the next one once it is done
        assert player.state()["session"] == "b"
    finally:
        player.close()


def test_a_session_without_samples_is_refused(tmp_path: Path) -> None:
    scenario = load_scenario("phantom-master-slave")
    empty = tmp_path / "empty.mcap"
    writer = SessionWriter(empty, _metadata(scenario))
    writer.finish()
    with pytest.raises(SessionError, match="no samples"):
        StreamedSession.open(empty)


def _player_in_blocks_of_8(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                           ) -> tuple[ConsolePlayer, list[float]]:
    """A player on a 400-sample session "run" (1 ms apart in session time) read in
    blocks of 8, and the clock it plays by (`now[0]`, s)."""
    monkeypatch.setattr(streamed, "BLOCK_SAMPLES", 8)
    monkeypatch.setattr(replay, "BLOCK_SAMPLES", 8)
    _write(tmp_path / "run.mcap", [0.01 * k for k in range(400)])
    now = [0.0]
    player = ConsolePlayer(tmp_path, worker=_NoWorker(),  # type: ignore[arg-type]
                           clock=lambda: now[0])
    return player, now


def test_the_stream_finds_its_samples_read_ahead(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # The stream asks for the current sample on the web server's event loop: the scene's
    # frames and a seek read the file ahead of it, so that it does not wait for the file.
    player, now = _player_in_blocks_of_8(tmp_path, monkeypatch)
    try:
        player.start("run")
        session = player._require().session
        reads_in_current = []
        real_messages = session._messages
        in_current = [False]

        def counted(*args: Any) -> Any:
            reads_in_current.append(in_current[0])
            return real_messages(*args)

        monkeypatch.setattr(session, "_messages", counted)

        def stream_tick() -> dict[str, Any]:
            in_current[0] = True
            try:
                return player.current()  # type: ignore[return-value]
            finally:
                in_current[0] = False

        player.seek(1.0)  # twin time: the samples are 10 ms apart
        assert stream_tick()["sample"]["step"] == 100
        player.play()
        for _ in range(140):
            now[0] += 0.002  # 2 samples a tick: a new block every 4 ticks
            stream_tick()  # before the scene's frame, the stream reaches a block first
            player.frame()
        assert reads_in_current and not any(reads_in_current), reads_in_current.count(True)
    finally:
        player.close()


def test_a_long_trace_leaves_the_replays_blocks_in_the_cache(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A 20 s trace at 1 kHz reads 40 blocks: it used to push out the 16 kept, the block
    read ahead among them, and the stream's next read, on the web server's event loop,
    waited for the file."""
    monkeypatch.setattr(streamed, "CACHED_BLOCKS", 2)
    player, now = _player_in_blocks_of_8(tmp_path, monkeypatch)
    try:
        player.start("run")
        player.seek(3.0)  # sample 300 (twin time 10 ms apart), in block 37 of 8 samples
        player.play()
        player.frame()  # reads block 38 ahead
        session = player._require().session
        reads = []
        real_messages = session._messages
        monkeypatch.setattr(session, "_messages",
                            lambda *args: reads.append(args) or real_messages(*args))
        trace = player.trace()
        assert len(trace["columns"]["t"]) > 8 * 2 and len(reads) > 2  # it read the file
        reads.clear()
        now[0] += 0.006  # into block 38
        assert player.current()["sample"]["step"] == 306  # type: ignore[index]
        assert reads == []
    finally:
        player.close()
