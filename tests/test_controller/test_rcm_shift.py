"""controller.rcm_shift: the admittance's maths, its thresholds, its stiffness estimate,
and in the twin a recovery where the paper's Eq. 3 does not recover."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.cycle import ControlCycle, twin_cycle
from controller.forces import base_to_sensor
from controller.kinematics import HpsmKinematics
from controller.master import MasterScript
from controller.metrics import summary_metrics
from controller.params import ControllerParams
from controller.rcm_shift import (
    MIN_MEASURED_SHIFT_MM,
    RELEASE_AFTER_S,
    SECANT_GATE,
    STIFFNESS_RANGE,
    STIFFNESS_SMOOTHING,
    TARGET_FRACTION_OF_BETA,
    ShiftState,
    estimated_stiffness,
    lateral,
    shift_velocity,
)
from controller.scenario import load_scenario
from controller.simulation import Simulation, approximator_for, run_scenario, run_to_end
from controller.step import LearningState, OperatorCommand, controller_step

AXIS = (0.0, 0.0, -1.0)
PRIOR = 2000.0


def velocity(state: ShiftState, force: tuple[float, float, float], *, beta: float = 100.0,
             c: float = 100.0, time_constant_s: float = 0.03, max_speed: float = 10.0,
             max_offset: float = 4.0, step_s: float = 0.1, master_still: bool = True
             ) -> tuple[tuple[float, float, float], ShiftState]:
    norm = math.sqrt(sum(f * f for f in force))
    return shift_velocity(state, force, norm, AXIS, beta, c, PRIOR, time_constant_s,
                          max_speed, max_offset, step_s, master_still)


def test_lateral_is_perpendicular_to_the_axis() -> None:
    axis = tuple(np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0]))
    part = lateral((120.0, -40.0, 300.0), axis)
    assert abs(float(np.dot(part, axis))) < 1e-9
    # What is left is along the axis.
    rest = np.array((120.0, -40.0, 300.0)) - np.array(part)
    assert np.linalg.norm(np.cross(rest, axis)) < 1e-9


@pytest.mark.parametrize("step_s", [0.1, 0.01, 0.001])
def test_one_step_on_the_estimated_spring_closes_step_over_tau_plus_step(step_s: float
                                                                        ) -> None:
    """Backward Euler of dx/dt = (|F| - F*) / (k tau) against F = k (d - x)."""
    force = (0.0, -900.0, 0.0)
    v, _ = velocity(ShiftState(True, PRIOR), force, step_s=step_s, max_speed=1e9)
    target = TARGET_FRACTION_OF_BETA * 100.0
    after = 900.0 - PRIOR * math.hypot(*v) * step_s
    assert (900.0 - after) / (900.0 - target) == pytest.approx(step_s / (0.03 + step_s))
    assert v[1] < 0 and v[0] == 0.0 and v[2] == 0.0  # toward the force


def test_it_starts_above_beta_plus_c_and_lets_go_at_beta() -> None:
    idle = ShiftState.initial(PRIOR)
    assert velocity(idle, (0.0, 190.0, 0.0))[1].active is False
    v, on = velocity(idle, (0.0, 210.0, 0.0))
    assert on.active and v[1] > 0
    # Between beta and beta + c it keeps going once started ...
    v, still = velocity(on, (0.0, 150.0, 0.0))
    assert still.active and v[1] > 0
    # ... and lets go once |tau| has stayed at or below beta for RELEASE_AFTER_S, still
    # shifting toward its target until then.
    state, held_s = still, 0.0
    while True:
        v, state = velocity(state, (0.0, 95.0, 0.0), step_s=0.01)
        if not state.active:
            break
        held_s += 0.01
        assert v[1] > 0
    assert held_s == pytest.approx(RELEASE_AFTER_S - 0.01) and v == (0.0, 0.0, 0.0)
    # Above beta again the wait starts over.
    _, again = velocity(ShiftState(True, PRIOR, below_beta_s=0.09), (0.0, 150.0, 0.0),
                        step_s=0.01)
    assert again.active and again.below_beta_s == 0.0


def test_the_speed_is_capped() -> None:
    v, _ = velocity(ShiftState(True, PRIOR), (5000.0, 0.0, 0.0), max_speed=2.5,
                    time_constant_s=0.001)
    assert math.hypot(*v) == pytest.approx(2.5)


def spring_run(stiffness_of_step: list[float], disturbance_mm: list[float],
               step_s: float = 0.01) -> list[float]:
    """The module against a lateral spring F = k (d - x) along y, whose rest d and
    stiffness k change by step; the stiffness estimate after each step."""
    state, x, estimates = ShiftState(True, PRIOR), 0.0, []
    for k, d in zip(stiffness_of_step, disturbance_mm, strict=True):
        force = (0.0, k * (d - x), 0.0)
        v, state = velocity(state, force, beta=0.0, c=0.0, step_s=step_s, max_offset=100.0)
        x += v[1] * step_s
        estimates.append(state.stiffness_mN_per_mm)
    return estimates


@pytest.mark.parametrize("step_s", [0.1, 0.01])
def test_the_stiffness_estimate_converges_on_a_step_change_of_stiffness(step_s: float
                                                                        ) -> None:
    """The trocar's rest moves by 0.5 mm every 20 steps (each a new push to yield to);
    the stiffness goes from the prior to 2.5 times it at step 100 (beyond the gate a
    secant below the estimate must pass), then down to 1.6 times it at step 200. Up, the
    first measured shift sets it; down, the smoothed secants bring it there."""
    steps = 300
    k = [PRIOR if i < 100 else 2.5 * PRIOR if i < 200 else 1.6 * PRIOR for i in range(steps)]
    d = [0.5 * (1 + i // 20) for i in range(steps)]
    estimates = spring_run(k, d, step_s)
    assert estimates[99] == pytest.approx(PRIOR, rel=0.02)
    assert estimates[101] == pytest.approx(2.5 * PRIOR, rel=0.02)
    assert estimates[199] == pytest.approx(2.5 * PRIOR, rel=0.02)
    assert estimates[-1] == pytest.approx(1.6 * PRIOR, rel=0.05)


def test_a_secant_below_the_estimate_by_more_than_the_gate_is_not_taken() -> None:
    """The eye turning under the tool adds force the shift did not take away: a secant
    far below the estimate is not taken (it would overshoot); one above is, whole."""
    state = ShiftState(True, PRIOR, force_mN=(0.0, 900.0, 0.0), shift_mm=(0.0, 0.05, 0.0),
                       measurable=True)
    # 40 mN for 0.05 mm: 800 mN/mm, below PRIOR / SECANT_GATE.
    assert PRIOR / SECANT_GATE > 800.0
    assert estimated_stiffness(state, (0.0, 860.0, 0.0), PRIOR) == PRIOR
    # 75 mN for 0.05 mm: 1500 mN/mm, taken with the smoothing.
    assert estimated_stiffness(state, (0.0, 825.0, 0.0), PRIOR) == pytest.approx(
        PRIOR + STIFFNESS_SMOOTHING * (1500.0 - PRIOR))
    # 250 mN for 0.05 mm: 5000 mN/mm, taken whole.
    assert estimated_stiffness(state, (0.0, 650.0, 0.0), PRIOR) == pytest.approx(5000.0)
    short = replace(state, shift_mm=(0.0, MIN_MEASURED_SHIFT_MM / 2, 0.0))
    assert estimated_stiffness(short, (0.0, 860.0, 0.0), PRIOR) == PRIOR


def test_a_shift_made_while_the_master_turned_the_tool_measures_nothing() -> None:
    """The master's rotation moves the tool at the trocar too (by the RCM's depth error
    times the angle): the force's change is not the shift's alone."""
    _, state = velocity(ShiftState(True, PRIOR), (0.0, 900.0, 0.0), master_still=False)
    assert state.shift_mm is not None and not state.measurable
    # 800 mN gone for a shift that would take 650 mN of it at the prior.
    assert estimated_stiffness(state, (0.0, 100.0, 0.0), PRIOR) == PRIOR
    assert estimated_stiffness(replace(state, measurable=True), (0.0, 100.0, 0.0),
                               PRIOR) > PRIOR


def test_the_offset_stays_within_its_cap() -> None:
    """Pushed on and on toward +y, the RCM point stops at the cap; pushed sideways there
    it slides along it; with the cap lowered below the offset it holds, it is not pulled
    back."""
    state, offset = ShiftState(True, PRIOR), np.zeros(3)
    for _ in range(40):
        v, state = velocity(state, (0.0, 1200.0, 0.0), max_offset=2.0)
        offset += np.array(v) * 0.1
    np.testing.assert_allclose(state.offset_mm, offset, atol=1e-12)
    assert np.linalg.norm(offset) == pytest.approx(2.0) and offset[1] == pytest.approx(2.0)
    v, state = velocity(state, (1200.0, 0.0, 0.0), max_offset=2.0)
    assert v[0] > 0 and np.linalg.norm(state.offset_mm) == pytest.approx(2.0)
    before = state.offset_mm
    v, state = velocity(state, (0.0, 1200.0, 0.0), max_offset=1.0)
    assert np.linalg.norm(state.offset_mm) == pytest.approx(np.linalg.norm(before))
    v, state = velocity(state, (0.0, -1200.0, 0.0), max_offset=1.0)
    assert np.linalg.norm(state.offset_mm) < np.linalg.norm(before)  # back: allowed


def test_the_offset_counts_what_a_clamp_let_happen() -> None:
    v, state = velocity(ShiftState(True, PRIOR), (0.0, 900.0, 0.0))
    half = state.done(0.5)
    np.testing.assert_allclose(half.offset_mm, np.array(v) * 0.05, atol=1e-12)
    np.testing.assert_allclose(half.shift_mm, np.array(v) * 0.05, atol=1e-12)


def test_the_cap_holds_the_rcm_point_in_the_twin() -> None:
    """The eye turned pi/6 (the trocar 6 mm away) with a 2 mm cap: the RCM point in
    use moves 2 mm from where it was placed and no further, while |tau| stays high;
    reset learning keeps the offset (the RCM point stays), a new RCM depth starts it
    afresh."""
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"', "controller.rcm_shift_max_offset_mm=2.0",
        f"events.0.angle_rad={math.pi / 6!r}", "eye.slip_force_mN=100000.0"])
    sim = Simulation.from_scenario(scenario)
    start = sim.rcm_point_mm.copy()
    samples = run_to_end(sim)
    moved = [float(np.linalg.norm(s.rcm_point_mm - start)) for s in samples]
    assert max(moved) == pytest.approx(2.0)
    assert samples[-1].tau_norm_mN > 1000.0
    sim.reset_learning()
    assert math.hypot(*sim.shift.offset_mm) == pytest.approx(2.0)
    sim.set_params(rcm_depth_mm=15.0)
    assert sim.shift.offset_mm == (0.0, 0.0, 0.0)


def test_the_estimate_stays_within_its_range_of_the_prior() -> None:
    # The stiffness climbs by 1.5 a time to 8 times the prior.
    k = [PRIOR * 1.5 ** min(i // 40, 5) for i in range(400)]
    d = [0.5 * (1 + i // 20) for i in range(400)]
    estimates = spring_run(k, d)
    assert max(estimates) == pytest.approx(STIFFNESS_RANGE[1] * PRIOR)


def test_the_shift_translates_the_tool_and_turns_nothing() -> None:
    """The joint motion the step adds moves the tool point at the RCM by the shift's
    velocity and leaves the RCM angles as they are (finite differences on the robot;
    the tool's material point is the axis point at the RCM's depth plus the insertion
    q5 along the axis)."""
    robot = HpsmKinematics()
    scenario = load_scenario("phantom-master-slave")
    approximator = approximator_for(scenario, robot)
    q = np.array([0.4, -0.3, 0.1, 0.2, 1.0])
    params = ControllerParams(human_caused_mode="rcm-shift")
    rcm = robot.point_on_axis(q, params.rcm_depth_mm)
    pose = robot.pose(q)
    tau_xyz = np.array([300.0, -150.0, 0.0])
    tau_abc = base_to_sensor(tau_xyz, np.array(pose.theta_rad))
    out = controller_step(params, robot, approximator, LearningState.zeros(
        approximator.n_centres), q, tau_abc, OperatorCommand.zero(), 0.01, rcm)
    assert out.module == "rcm-shift" and not out.learning
    h = 1e-4
    q_next = q + h * out.qdot_mm_s
    depth = float(np.dot(rcm - np.array(pose.gimbal_a_mm), np.array(pose.axis)))
    moved = (robot.point_on_axis(q_next, depth) - robot.point_on_axis(q, depth)) / h \
        + out.qdot_mm_s[4] * np.array(pose.axis)
    np.testing.assert_allclose(moved, out.rcm_velocity_mm_s, atol=1e-3)
    np.testing.assert_allclose((np.array(robot.angles(q_next)) - robot.angles(q)) / h,
                               0.0, atol=1e-6)
    # Toward the lateral force.
    assert float(np.dot(out.rcm_velocity_mm_s, lateral(tuple(out.tau_xyz_mN),
                                                       pose.axis))) > 0


def recovery_s(mode: str, overrides: list[str]) -> float | None:
    scenario = load_scenario("phantom-master-slave",
                             [f"controller.human_caused_mode={mode}", *overrides])
    samples = run_scenario(scenario, "adaptive", 0)
    return summary_metrics(scenario, "adaptive", 0, samples)["recovery_s"]


@pytest.mark.parametrize(("case", "step_s"), [
    (["events.0.axis=[0.0, 1.0, 0.0]"], 0.1), (["events.0.axis=[0.0, 1.0, 0.0]"], 0.01),
    # Twice as stiff: the first shift after the rotation overshoots, the next one
    # divides by the stiffness that shift measured.
    (["eye.rotational_stiffness_mNmm_per_rad=676000.0"], 0.1)])
def test_rcm_shift_recovers_where_the_paper_s_module_does_not(case: list[str],
                                                              step_s: float) -> None:
    """The eye turned about y in place of x, or a stiffer tissue: Eq. 3's module leaves
    |tau| above beta + c for longer than 0.2 s after the rotation, rcm-shift brings it
    below in that time."""
    case = [*case, f"run.step_s={step_s}"]
    paper = recovery_s("paper", case)
    assert paper is None or paper > 0.2
    shifted = recovery_s("rcm-shift", case)
    assert shifted is not None and shifted <= 0.2 + 1e-9


@pytest.mark.parametrize("step_s", [0.1, 0.01])
def test_with_the_master_still_it_leaves_no_more_than_beta_on_the_sclera(step_s: float
                                                                         ) -> None:
    """Found in the console: released at the first sample below beta, the eye's damped
    yield brought the force back to 170 mN, above beta and below beta + c, for good."""
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"', f"run.step_s={step_s}"])
    sim = Simulation.from_scenario(scenario)
    sim.events.clear()
    for step in range(round(5.0 / step_s)):
        if step == round(1.0 / step_s):
            sim.rotate_eye(math.pi / 18, (0.0, 1.0, 0.0), 0.5)
        sample = sim.step(OperatorCommand.zero())
    assert sample.module == "idle"
    # At beta, give or take the sensor's 10 mN resolution.
    assert sample.tau_norm_mN <= scenario.controller.beta_mN + \
        scenario.plant.sensor.resolution_mN
    assert sample.rcm_point_mm[0] > 1.5  # it followed the trocar, 2.1 mm in +x


def test_the_paper_mode_is_the_default_and_moves_no_rcm_point() -> None:
    scenario = load_scenario("phantom-master-slave")
    assert scenario.controller.human_caused_mode == "paper"
    samples = run_scenario(scenario, "adaptive", 0)
    assert {tuple(s.rcm_point_mm) for s in samples} == {tuple(samples[0].rcm_point_mm)}
    assert "rcm-shift" not in {s.module for s in samples}


def test_rcm_shift_learns_nothing_on_a_step_a_joint_limit_blocks() -> None:
    """q3 at its -12 mm stop and the master turning further into it with |tau| above
    beta: the paper's mode learns from the motion that did not happen (as the paper
    does; freezing it there would move Table I's adaptive reduction from 59.8 to
    57.6 %), rcm-shift does not."""
    learned = {}
    for mode in ("paper", "rcm-shift"):
        scenario = load_scenario("phantom-master-slave", [
            f'controller.human_caused_mode="{mode}"',
            "robot.initial_q_mm=[-5.3, 0.0, -12.0, 0.0, 0.0]"])
        sim = Simulation.from_scenario(scenario)
        sim.events.clear()
        sample = sim.step(OperatorCommand(np.array([0.1, 0.0])))
        assert sample.at_limit[2] and sample.module == "robot-caused"
        assert sample.learning == (mode == "paper")
        learned[mode] = float(np.linalg.norm(sim.learning.weights))
    assert learned["paper"] > 0.0 == learned["rcm-shift"]


def test_the_console_s_cycle_moves_the_rcm_point_as_the_headless_twin_does() -> None:
    """controller.cycle (the console and re-simulation) against Simulation.step (run,
    reproduce): the same samples, RCM point included, through an rcm-shift recovery."""
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"', "events.0.axis=[0.0, 1.0, 0.0]",
        "safety.max_joint_speed_mm_s=1000.0", "safety.force_limit_mN=100000.0"])
    headless = Simulation.from_scenario(scenario)
    cycle = twin_cycle(Simulation.from_scenario(scenario), trips=False)
    script = MasterScript(list(scenario.master.segments))
    moved = False
    while not script.done(headless.plant_state.t_s):
        command = script.command(headless.plant_state.t_s)
        expected, got = headless.step(command), cycle.step(command).sample
        assert got is not None
        np.testing.assert_array_equal(got.q_mm, expected.q_mm)
        np.testing.assert_array_equal(got.rcm_point_mm, expected.rcm_point_mm)
        assert got.module == expected.module and got.learning == expected.learning
        moved |= bool(np.any(got.rcm_point_mm != cycle.runtime.rcm_point_mm))
    assert moved


def recovering_cycle(**safety: float) -> tuple[ControlCycle, MasterScript]:
    """The console's cycle on the twin in rcm-shift, the eye turned about y."""
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"', "events.0.axis=[0.0, 1.0, 0.0]",
        *(f"safety.{key}={value!r}" for key, value in safety.items())])
    return (twin_cycle(Simulation.from_scenario(scenario), trips=False),
            MasterScript(list(scenario.master.segments)))


def step_until_shifting(cycle: ControlCycle, script: MasterScript) -> None:
    while not cycle.runtime.shift.active:
        cycle.step(script.command(cycle.plant.t_s))


def test_a_held_step_releases_the_shift_and_keeps_the_estimate() -> None:
    cycle, script = recovering_cycle()
    step_until_shifting(cycle, script)
    estimate = cycle.runtime.shift.stiffness_mN_per_mm
    cycle.supervisor.latch_estop()
    point = cycle.runtime.rcm_point_mm.copy()
    result = cycle.step(script.command(cycle.plant.t_s))
    assert result.sample is not None and result.sample.module == "idle"
    assert not cycle.runtime.shift.active
    assert cycle.runtime.shift.stiffness_mN_per_mm == estimate
    np.testing.assert_array_equal(cycle.runtime.rcm_point_mm, point)


def test_a_change_of_strategy_releases_the_shift() -> None:
    cycle, script = recovering_cycle()
    step_until_shifting(cycle, script)
    cycle.runtime.set_params(cycle.plant.sim.plant_state.q_mm, strategy="fixed")
    assert not cycle.runtime.shift.active and cycle.runtime.shift.shift_mm is None


def test_a_speed_clamp_scales_the_shift_the_estimate_divides_by() -> None:
    """With the supervisor's joint-speed limit scaling the command, the RCM point moves
    by the part that was sent, and the next secant divides by that part."""
    cycle, script = recovering_cycle(max_joint_speed_mm_s=1.0)
    clamped = 0
    for _ in range(80):
        before = cycle.runtime.rcm_point_mm.copy()
        result = cycle.step(script.command(cycle.plant.t_s))
        shift = cycle.runtime.shift
        moved = cycle.runtime.rcm_point_mm - before
        if shift.shift_mm is not None and "joint-speed" in cycle.supervisor.clamping:
            clamped += 1
            np.testing.assert_allclose(moved, shift.shift_mm, atol=1e-12)
            assert result.sample is not None
            assert float(np.abs(result.sample.qdot_cmd_mm_s).max()) <= 1.0 + 1e-9
    assert clamped > 0


def test_a_step_a_joint_limit_blocks_moves_no_rcm_point() -> None:
    scenario = load_scenario("phantom-master-slave", [
        'controller.human_caused_mode="rcm-shift"',
        "robot.initial_q_mm=[-5.3, 0.0, -12.0, 0.0, 0.0]", "eye.trocar_mm=[-3.0, 0.0, -16.0]"])
    sim = Simulation.from_scenario(scenario)
    sim.events.clear()
    start = sim.rcm_point_mm.copy()
    for _ in range(10):
        sample = sim.step(OperatorCommand(np.array([0.1, 0.0])))
        assert sample.at_limit[2]
    np.testing.assert_array_equal(sim.rcm_point_mm, start)
