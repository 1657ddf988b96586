"""The safety supervisor on its own: it sees readings, health and commands, nothing
of the strategy. Trips latch and are reset only once their cause is gone; clamps keep
the command's direction."""

from __future__ import annotations

import numpy as np
import pytest

from controller.plant import PlantHealth, PlantReading
from controller.safety import (
    ResetRefusedError,
    SafetyConfigError,
    SafetyLimits,
    Supervisor,
    Trip,
    split_safety_overrides,
    with_safety_overrides,
)

LOWER, UPPER = np.full(5, -12.0), np.full(5, 12.0)
LINK_UP = PlantHealth(kind="udp", connected=True, robot_session=1)


def reading(force_mN: float = 100.0, age: int = 0, q: float = 0.0,
            fault: bool = False, age_s: float | None = None) -> PlantReading:
    """age: in periods; age_s: in s (default: age periods of 10 ms)."""
    return PlantReading(q_mm=np.full(5, q), tau_abc_mN=np.array([force_mN, 0.0, 0.0]),
                        t_s=0.0, age_periods=age,
                        age_s=age * 0.01 if age_s is None else age_s, robot_fault=fault)


def supervisor(**limits: object) -> Supervisor:
    return Supervisor(SafetyLimits(**limits), LOWER, UPPER)  # type: ignore[arg-type]


def reasons(trips: list[Trip]) -> list[str]:
    return [t.reason for t in trips]


def test_a_force_above_the_limit_trips_at_once_and_stays_latched() -> None:
    sup = supervisor(force_limit_mN=800.0)
    assert reasons(sup.check(reading(799.0), LINK_UP, 0, 0.0)) == []
    assert sup.motion_allowed
    trips = sup.check(reading(801.0), LINK_UP, 1, 0.01)
    assert reasons(trips) == ["force-limit"] and trips[0].step == 1
    assert trips[0].values["force_mN"] > trips[0].values["limit_mN"] == 800.0
    assert not sup.motion_allowed
    assert sup.check(reading(900.0), LINK_UP, 2, 0.02) == []  # latched, not repeated
    with pytest.raises(ResetRefusedError, match="force-limit"):
        sup.reset()
    assert not sup.motion_allowed  # a refused reset changes nothing
    sup.check(reading(100.0), LINK_UP, 3, 0.03)  # relieved: still latched
    assert not sup.motion_allowed
    assert sup.reset() == ["force-limit"] and sup.motion_allowed
    assert sup.state_dict()["counters"]["trips"]["force-limit"] == 1


def test_stale_data_holds_at_the_periods_bound_and_trips_at_the_time_bound() -> None:
    sup = supervisor(max_stale_periods=3, max_stale_s=0.25)
    for age in (0, 1, 2):
        assert sup.check(reading(age=age), LINK_UP, age, 0.0) == []
        assert not sup.stale_hold(reading(age=age))
    # 3 to 24 periods of 10 ms: held (no command), not latched.
    for age in (3, 10, 24):
        assert sup.check(reading(age=age), LINK_UP, age, 0.0) == []
        assert sup.stale_hold(reading(age=age)) and sup.clamping == ("stale-hold",)
    assert sup.state_dict()["counters"]["clamped_steps"]["stale-hold"] == 3
    # Old in periods but not in time (the console's own loop was late): no trip either.
    assert sup.check(reading(age=30, age_s=0.1), LINK_UP, 30, 0.0) == []
    trips = sup.check(reading(age=25), LINK_UP, 25, 0.0)
    assert reasons(trips) == ["stale-sensor"] and trips[0].values["age_periods"] == 25
    assert trips[0].values["age_s"] == pytest.approx(0.25)
    sup.check(reading(age=0), LINK_UP, 26, 0.0)
    assert sup.reset() == ["stale-sensor"]


def test_stale_data_trips_at_the_configured_age_without_a_time_bound() -> None:
    sup = supervisor(max_stale_periods=3, max_stale_s=0.0)
    for age in (0, 1, 2):
        assert sup.check(reading(age=age), LINK_UP, age, 0.0) == []
    trips = sup.check(reading(age=3), LINK_UP, 3, 0.0)
    assert reasons(trips) == ["stale-sensor"] and trips[0].values["age_periods"] == 3
    with pytest.raises(ResetRefusedError, match="stale"):
        sup.reset()
    sup.check(reading(age=0), LINK_UP, 4, 0.0)
    assert sup.reset() == ["stale-sensor"]


def test_no_link_no_reading_restart_and_robot_fault_trip() -> None:
    sup = supervisor()
    down = PlantHealth(kind="udp", connected=False, detail="waiting for the robot")
    assert reasons(sup.check(None, down, 0, 0.0)) == ["disconnected"]
    assert reasons(sup.check(None, LINK_UP, 1, 0.0)) == ["stale-sensor"]  # no reading yet
    sup.check(reading(), LINK_UP, 2, 0.0)
    assert sorted(sup.reset()) == ["disconnected", "stale-sensor"]
    restarted = PlantHealth(kind="udp", connected=True, robot_session=2, restarts=1)
    assert reasons(sup.check(reading(), restarted, 3, 0.0)) == ["robot-restarted"]
    assert sup.reset() == ["robot-restarted"]  # the restart is over once seen
    assert reasons(sup.check(reading(fault=True), restarted, 4, 0.0)) == ["robot-fault"]
    with pytest.raises(ResetRefusedError):
        sup.reset()


def test_the_emergency_stop_is_a_latch_of_its_own() -> None:
    sup = supervisor()
    assert sup.latch_estop() and not sup.latch_estop()
    assert not sup.motion_allowed and sup.reset() == []  # a reset of trips leaves it
    assert sup.release_estop() and sup.motion_allowed and not sup.release_estop()


def test_speed_clamp_scales_the_whole_command() -> None:
    sup = supervisor(max_joint_speed_mm_s=5.0)
    qdot = np.array([10.0, -2.0, 4.0, 0.0, 1.0])
    limited = sup.limit(qdot, np.zeros(5), 0.01, 0, 0.0)
    assert not isinstance(limited, Trip)
    assert limited.clamps == ("joint-speed",)
    assert np.abs(limited.qdot_mm_s).max() == pytest.approx(5.0)
    np.testing.assert_allclose(limited.qdot_mm_s / np.linalg.norm(limited.qdot_mm_s),
                               qdot / np.linalg.norm(qdot))  # same direction
    slow = sup.limit(qdot / 4, np.zeros(5), 0.01, 1, 0.0)
    assert not isinstance(slow, Trip) and slow.clamps == ()
    np.testing.assert_array_equal(slow.qdot_mm_s, qdot / 4)


def test_joint_limit_clamp_stops_the_step_at_the_limit_and_flags_the_joint() -> None:
    sup = supervisor(joint_upper_mm=(2.0, 12.0, 12.0, 12.0, 12.0),
                     joint_lower_mm=(-12.0,) * 5)
    q = np.array([1.99, 0.0, 0.0, 0.0, 0.0])
    qdot = np.array([2.0, 1.0, 0.0, 0.0, 0.0])  # q1 would reach 2.01 in 10 ms
    limited = sup.limit(qdot, q, 0.01, 0, 0.0)
    assert not isinstance(limited, Trip)
    assert limited.clamps == ("joint-limit",)
    assert q[0] + limited.qdot_mm_s[0] * 0.01 == pytest.approx(2.0)
    assert limited.qdot_mm_s[1] / limited.qdot_mm_s[0] == pytest.approx(0.5)  # direction
    assert limited.at_limit.tolist() == [True, False, False, False, False]
    at_limit = sup.limit(qdot, np.array([2.0, 0, 0, 0, 0]), 0.01, 1, 0.0)
    assert not isinstance(at_limit, Trip)
    np.testing.assert_array_equal(at_limit.qdot_mm_s, 0.0)
    inward = sup.limit(-qdot, np.array([2.0, 0, 0, 0, 0]), 0.01, 2, 0.0)
    assert not isinstance(inward, Trip) and inward.clamps == ()


def test_a_non_finite_command_trips() -> None:
    sup = supervisor()
    result = sup.limit(np.array([0.0, np.nan, 0.0, 0.0, 0.0]), np.zeros(5), 0.01, 5, 0.05)
    assert isinstance(result, Trip) and result.reason == "invalid-command"
    assert not sup.motion_allowed


def test_a_supervisor_without_trips_only_clamps() -> None:
    sup = Supervisor(SafetyLimits(force_limit_mN=10.0), LOWER, UPPER, trips=False)
    assert sup.check(reading(5000.0), PlantHealth(kind="twin", connected=False), 0, 0.0) \
        == []
    assert sup.motion_allowed


def test_limits_come_from_a_safety_table_and_bad_values_are_named() -> None:
    limits = SafetyLimits.from_scenario_raw({"safety": {"force_limit_mN": 2000,
                                                        "max_stale_periods": 5}})
    assert limits.force_limit_mN == 2000.0 and limits.max_stale_periods == 5
    assert SafetyLimits.from_scenario_raw({}) == SafetyLimits()
    for table, words in (({"force_limit": 1}, "unknown safety key"),
                         ({"force_limit_mN": 0}, "force_limit_mN"),
                         ({"force_limit_mN": "high"}, "force_limit_mN"),
                         ({"max_stale_periods": 0}, "max_stale_periods"),
                         ({"max_stale_periods": 2.5}, "max_stale_periods"),
                         ({"max_stale_s": -0.1}, "max_stale_s"),
                         ({"joint_lower_mm": [1, 2]}, "joint_lower_mm"),
                         ({"joint_lower_mm": [5] * 5, "joint_upper_mm": [4] * 5}, "below")):
        with pytest.raises(SafetyConfigError, match=words):
            SafetyLimits.from_mapping(table)


def test_safety_overrides_split_off_and_travel_in_the_scenario() -> None:
    others, safety = split_safety_overrides(["beta_mN=50", "safety.force_limit_mN=900"])
    assert others == ["beta_mN=50"] and safety == {"force_limit_mN": 900}
    raw = {"name": "x", "run": {"step_s": 0.1}}
    assert with_safety_overrides(raw, {}) is raw
    assert with_safety_overrides(raw, safety)["safety"] == {"force_limit_mN": 900}
    assert "safety" not in raw  # a copy
    with pytest.raises(SafetyConfigError):
        with_safety_overrides(raw, {"force_limit_mN": -1})
