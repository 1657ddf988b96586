"""The console's event log: what an entry keeps of an event, the module changes it
derives from the samples, repeated clamps counted on one entry, the bounded ring, a
recorded session's log made as the live one, and GET /api/events and
/api/replay/events on a running console."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

from support.browser import api, wait_for
from support.cli import RunningConsole

from controller.clock import TIME_TOLERANCE_S
from controller.events import EventKind
from server.web.event_log import MODULE_HOLD_S, EventLog, session_entries


@dataclass(frozen=True)
class FakeSample:
    t_s: float
    module: str


def feed(log: EventLog, modules: list[str], step_s: float = 0.01, t0_s: float = 0.0) -> None:
    for k, module in enumerate(modules):
        log.sample(FakeSample(t0_s + k * step_s, module))


def test_an_entry_keeps_time_source_text_and_only_whitelisted_data() -> None:
    log = EventLog(clock=lambda: 1700000000.5)
    log.event(EventKind.EYE_ROTATION, 12, 0.12, {"angle_rad": 0.17453, "axis": [0, 1, 0],
                                                  "duration_s": 0.5, "source": "panel"})
    log.event(EventKind.PLANT_LINK, 13, 0.13, {"connected": False, "detail": "timeout",
                                                "robot_session": "secret-id", "source": "plant"})
    log.event(EventKind.PARAMS, 14, 0.14, {"changes": {"beta_mN": 120.0},
                                            "params": {"beta_mN": 120.0, "c_mN": 100.0},
                                            "source": "keyboard"})
    entries = log.since(0)["events"]
    eye, link, params = entries
    assert eye == {"seq": 1, "kind": "eye-rotation", "t_s": 0.12, "wall_s": 1700000000.5,
                   "source": "panel", "text": "eye rotation 0.175 rad over 0.5 s",
                   "data": {"angle_rad": 0.17453, "axis": [0, 1, 0], "duration_s": 0.5}}
    assert "robot_session" not in link["data"] and "secret-id" not in json.dumps(link)
    assert link["text"] == "robot link DOWN" and link["source"] == "plant"
    assert params["data"] == {"changes": {"beta_mN": 120.0}}
    assert params["text"] == "params beta_mN 120" and params["source"] == "keyboard"


def test_plain_master_commands_are_left_out_presets_are_in() -> None:
    log = EventLog()
    log.event(EventKind.MASTER, 1, 0.01, {"theta1_rad_s": 0.05, "source": "keyboard"})
    log.event(EventKind.MASTER, 2, 0.02, {"theta1_rad_s": 0.0, "preset": "signal-set",
                                          "source": "api"})
    log.event(EventKind.MASTER, 3, 9.0, {"preset_ended": "signal-set", "reason": "finished",
                                         "source": "loop"})
    texts = [e["text"] for e in log.since(0)["events"]]
    assert texts == ["preset signal-set started", "preset signal-set ended (finished)"]


def test_a_module_is_entered_once_it_holds_and_a_flicker_is_not_logged() -> None:
    log = EventLog()
    hold_steps = round(MODULE_HOLD_S / 0.01)
    feed(log, ["idle"] * 10 + ["human-caused", "idle"] * 20
         + ["robot-caused"] * (hold_steps + 5) + ["idle"] * (hold_steps + 1))
    entries = log.since(0)["events"]
    assert [(e["data"]["left"], e["data"]["entered"]) for e in entries] == [
        ("idle", "robot-caused"), ("robot-caused", "idle")]
    # At the twin time it was entered, not when it had held.
    assert abs(entries[0]["t_s"] - 0.50) < 1e-9
    assert all(e["kind"] == "module" and e["source"] == "loop" for e in entries)


def test_the_module_hold_compares_within_the_twin_time_tolerance() -> None:
    # Twin times are sums of float steps: a hold short of MODULE_HOLD_S by less than
    # TIME_TOLERANCE_S has held.
    log = EventLog()
    log.sample(FakeSample(0.0, "idle"))
    log.sample(FakeSample(0.01, "robot-caused"))
    log.sample(FakeSample(0.01 + MODULE_HOLD_S - TIME_TOLERANCE_S / 2, "robot-caused"))
    assert [e["data"]["entered"] for e in log.since(0)["events"]] == ["robot-caused"]


def test_the_ring_is_bounded_and_since_gives_the_newer_entries() -> None:
    log = EventLog(maxlen=5)
    for k in range(12):
        log.event(EventKind.RESET_LEARNING, k, k * 0.1, {"source": "api"})
    answer = log.since(0)
    assert answer["seq"] == 12 and [e["seq"] for e in answer["events"]] == [8, 9, 10, 11, 12]
    assert [e["seq"] for e in log.since(10)["events"]] == [11, 12]
    assert log.since(12)["events"] == []


def test_recordings_are_entries_at_the_last_twin_time() -> None:
    log = EventLog()
    feed(log, ["idle"] * 3, t0_s=4.0)
    log.recording(True, "panel")
    log.recording(False, "api")
    started, stopped = log.since(0)["events"]
    assert (started["text"], started["source"], started["t_s"]) == \
        ("recording started", "panel", 4.02)
    assert (stopped["text"], stopped["source"]) == ("recording stopped", "api")


@dataclass(frozen=True)
class FakeIndex:
    """What session_entries reads of a StreamedSession."""

    events: list[dict[str, Any]]
    event_positions: list[int]
    event_log_times_ns: list[int]
    event_times_s: list[float]
    sample_t_s: list[float]
    sample_module: list[int]
    module_names: tuple[str, ...]
    sample_log_times_ns: list[int]
    sample_times_s: list[float]


def fake_index(events: list[tuple[int, dict[str, Any]]], modules: list[str],
               step_s: float = 0.01) -> FakeIndex:
    """A session of len(modules) samples step_s apart in twin and session time (session
    time 1 s ahead of twin time), and `events` (position, event) at their position."""
    names = tuple(dict.fromkeys(modules))
    times = [1.0 + k * step_s for k in range(len(modules))]
    event_times = [1.0 + p * step_s - step_s / 2 for p, _ in events]
    return FakeIndex([e for _, e in events], [p for p, _ in events],
                     [round(t * 1e9) for t in event_times], event_times,
                     [k * step_s for k in range(len(modules))],
                     [names.index(m) for m in modules], names,
                     [round(t * 1e9) for t in times], times)


def test_session_entries_carry_the_session_time_and_drop_plain_master() -> None:
    index = fake_index([(1, {"kind": "master", "step": 1, "t_s": 0.01,
                             "data": {"theta1_rad_s": 0.1}}),
                        (5, {"kind": "estop", "step": 5, "t_s": 0.05,
                             "data": {"source": "keyboard"}})], ["idle"] * 10)
    entries = session_entries(index, index.sample_t_s)
    assert entries == [{"seq": 1, "kind": "estop", "t_s": 0.05, "wall_s": 1.045,
                        "source": "keyboard", "text": "E-STOP latched", "data": {},
                        "session_s": index.event_times_s[1], "timeline_s": 0.05}]


def test_session_entries_derive_the_module_changes_as_the_live_log() -> None:
    hold_steps = round(MODULE_HOLD_S / 0.01)
    modules = (["idle"] * 10 + ["human-caused", "idle"] * 20
               + ["robot-caused"] * (hold_steps + 5) + ["idle"] * (hold_steps + 1))
    live = EventLog()
    feed(live, modules)
    index = fake_index([], modules)
    entries = session_entries(index, index.sample_t_s)
    keys = ("kind", "t_s", "source", "text", "data")
    assert [{k: e[k] for k in keys} for e in entries] == \
        [{k: e[k] for k in keys} for e in live.since(0)["events"]]
    assert len(entries) == 2
    # Placed at the sample that entered the module (session time 1 s ahead of twin time).
    assert abs(entries[0]["session_s"] - (1.0 + entries[0]["t_s"])) < 1e-9
    assert entries[0]["timeline_s"] == entries[0]["t_s"]


def clamp(reasons: list[str]) -> dict[str, Any]:
    return {"reasons": reasons, "detail": "q1", "source": "supervisor"}


def test_a_clamp_that_keeps_restarting_is_one_entry_with_a_count() -> None:
    log = EventLog()
    for k in range(40):  # flapping every other step for 0.8 s
        log.event(EventKind.SAFETY_CLAMP, 2 * k, 0.02 * k, clamp(["joint-speed"]))
    entries = log.since(0)["events"]
    assert len(entries) == 1
    assert entries[0]["data"]["count"] == 40 and entries[0]["t_s"] == 0.0
    assert entries[0]["data"]["last_t_s"] == 0.78
    assert entries[0]["text"] == "clamp joint-speed ×40 (to t 0.78)"
    assert entries[0]["seq"] == log.seq and entries[0]["replaces"] == log.seq - 1
    # A page that had the entry before learns which one the new entry stands for.
    assert log.since(log.seq - 1)["events"][0]["replaces"] == log.seq - 1


def test_trips_estops_and_other_clamps_keep_clamps_apart() -> None:
    log = EventLog()
    log.event(EventKind.SAFETY_CLAMP, 1, 0.01, clamp(["joint-speed"]))
    log.event(EventKind.SAFETY_CLAMP, 3, 0.03, clamp(["joint-limit"]))
    log.event(EventKind.SAFETY_CLAMP, 5, 0.05, clamp(["joint-limit"]))
    log.event(EventKind.SAFETY_TRIP, 6, 0.06, {"reason": "force", "detail": "",
                                               "source": "supervisor"})
    log.event(EventKind.SAFETY_TRIP, 6, 0.06, {"reason": "force", "detail": "",
                                               "source": "supervisor"})
    log.event(EventKind.SAFETY_CLAMP, 7, 0.07, clamp(["joint-limit"]))
    log.event(EventKind.ESTOP, 8, 0.08, {"source": "keyboard"})
    log.event(EventKind.ESTOP, 9, 0.09, {"source": "keyboard"})
    log.event(EventKind.SAFETY_CLAMP, 10, 0.10, clamp(["joint-limit"]))
    log.event(EventKind.SAFETY_CLAMP, 400, 4.0, clamp(["joint-limit"]))  # after the window
    texts = [e["text"] for e in log.since(0)["events"]]
    assert texts == ["clamp joint-speed", "clamp joint-limit ×2 (to t 0.05)",
                     "SAFETY TRIP force: ", "SAFETY TRIP force: ", "clamp joint-limit",
                     "E-STOP latched", "E-STOP latched", "clamp joint-limit",
                     "clamp joint-limit"]


def test_session_entries_count_repeated_clamps_at_the_first_one() -> None:
    index = fake_index([(2 * k, {"kind": "safety-clamp", "step": 2 * k, "t_s": 0.02 * k,
                                 "data": clamp(["joint-speed"])}) for k in range(10)],
                       ["idle"] * 30)
    [entry] = session_entries(index, index.sample_t_s)
    assert entry["data"]["count"] == 10 and entry["t_s"] == 0.0
    assert entry["session_s"] == index.event_times_s[0] and entry["timeline_s"] == 0.0


def test_the_console_logs_requests_with_their_source_and_replays_a_session_s_log(
        console: RunningConsole) -> None:
    url = console.url
    before = api(url, "/api/events")["seq"]
    api(url, "/api/recording/start", {"label": "log"})
    api(url, "/api/eye-rotation", {"angle_rad": 0.05, "axis": [0, 1, 0], "duration_s": 0.2})
    api(url, "/api/params", {"beta_mN": 110.0}, method="PUT")
    time.sleep(0.3)
    api(url, "/api/params", {"beta_mN": 100.0}, method="PUT")
    stopped = api(url, "/api/recording/stop", {})
    entries = wait_for(lambda: (e := api(url, f"/api/events?since={before}")["events"])
                       and any(x["text"] == "recording stopped" for x in e) and e,
                       what="the recording's stop in the log")
    texts = [(e["text"], e["source"]) for e in entries if e["kind"] != "module"]
    assert texts[:4] == [("recording started", "api"),
                         ("eye rotation 0.050 rad over 0.2 s", "api"),
                         ("params beta_mN 110", "api"), ("params beta_mN 100", "api")]
    # (A module entry is dated when the module was entered, which may precede a request
    # logged while the module was still holding.)
    times = [e["t_s"] for e in entries if e["kind"] != "module"]
    assert times == sorted(times)
    assert api(url, "/api/events")["seq"] >= entries[-1]["seq"]

    api(url, "/api/replay/start", {"session": stopped["last"]["id"]})
    try:
        replayed = api(url, "/api/replay/events")
        kinds = [(e["kind"], e["source"]) for e in replayed["events"]]
        assert ("eye-rotation", "api") in kinds and ("params", "api") in kinds
        eye = next(e for e in replayed["events"] if e["kind"] == "eye-rotation")
        assert eye["session_s"] >= 0 and eye["text"] == "eye rotation 0.050 rad over 0.2 s"
        assert api(url, "/api/replay")["end_t_s"] > eye["t_s"]
    finally:
        api(url, "/api/replay/stop", {})


def test_a_replayed_preset_logs_the_module_changes_that_were_logged_live(
        console: RunningConsole) -> None:
    url = console.url
    before = api(url, "/api/events")["seq"]
    api(url, "/api/recording/start", {"label": "modules"})
    wait_for(lambda: api(url, "/api/recording")["samples"] > 3, what="a few samples")
    api(url, "/api/master/preset", {"name": "signal-set"})
    wait_for(lambda: api(url, "/api/master")["preset"] == "signal-set", what="the preset")
    wait_for(lambda: api(url, "/api/master")["preset"] is None, 60, "the preset's end")
    time.sleep(0.5)  # the module it ends in has held
    stopped = api(url, "/api/recording/stop", {})
    live = wait_for(lambda: (e := api(url, f"/api/events?since={before}")["events"])
                    and any(x["text"] == "recording stopped" for x in e) and e,
                    what="the recording's stop in the log")
    seqs = [e["seq"] for e in live if e["kind"] == "recording"]
    keys = ("t_s", "source", "text", "data")
    live_modules = [{k: e[k] for k in keys} for e in live
                    if e["kind"] == "module" and seqs[0] < e["seq"] < seqs[1]]
    assert any(m["data"]["entered"] == "robot-caused" for m in live_modules), live_modules

    api(url, "/api/replay/start", {"session": stopped["last"]["id"]})
    try:
        replayed = api(url, "/api/replay/events")["events"]
    finally:
        api(url, "/api/replay/stop", {})
    assert [{k: e[k] for k in keys} for e in replayed if e["kind"] == "module"] \
        == live_modules
