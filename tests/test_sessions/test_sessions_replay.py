"""Replay player: play, pause, speed, seek over a recorded session (a fake clock)."""

from __future__ import annotations

import pytest
from support.sessions import scripted_session

from sessions.replay import Replay, ReplayClock
from sessions.streamed import StreamedSession


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_clock_play_pause_speed_seek():
    clock = FakeClock()
    player = ReplayClock(10.0, clock)
    clock.now += 5
    assert player.position_s == 0.0  # starts paused
    player.play()
    clock.now += 2
    assert player.position_s == pytest.approx(2.0)
    player.set_speed(4)
    clock.now += 1
    assert player.position_s == pytest.approx(6.0)
    player.pause()
    clock.now += 3
    assert player.position_s == pytest.approx(6.0)
    player.seek(1.5)
    player.set_speed(0.25)
    player.play()
    clock.now += 4
    assert player.position_s == pytest.approx(2.5)
    player.seek(99)
    assert player.position_s == 10.0 and player.at_end
    player.play()  # from the end: starts over
    assert player.position_s == 0.0
    for bad in (0.1, 9, 0, True, "2"):
        with pytest.raises(ValueError, match="speed"):
            player.set_speed(bad)
    assert player.speed == 0.25


def test_replay_frames_follow_the_session(tmp_path):
    path = tmp_path / "run.mcap"
    scenario, samples = scripted_session(path)
    session = StreamedSession.open(path)
    clock = FakeClock()
    replay = Replay(session, clock)
    first = replay.frame()
    assert first.index == 0 and first.seeked and first.sample == samples[0].to_dict()
    replay.clock.play()
    event_time = scenario.events[0].start_s
    clock.now += event_time + 0.05  # past the scripted eye rotation
    frame = replay.frame()
    assert frame.index == int((event_time + 0.05) / scenario.step_s)
    assert [s["step"] for s in frame.new_samples] == list(range(1, frame.index + 1))
    assert [e["kind"] for e in frame.events] == ["eye-rotation"]
    replay.clock.set_speed(8)
    clock.now += 0.1
    later = replay.frame()
    assert later.index > frame.index and not later.events and not later.seeked
    replay.seek(1.0)
    back = replay.frame()
    assert back.seeked and back.index == 10 and len(back.new_samples) == 11
    clock.now += 100
    assert replay.frame().ended
    session.close()
