"""The rcm-shift human-caused module, an opt-in deviation from the paper's Eq. 3.

Instead of turning the tool (Eq. 3) and storing the eye's displacement in kappa, the
RCM point in use moves laterally toward the force: an admittance, speed proportional
to the lateral force above a target, with a gain that follows the measured stiffness.
It acts from |tau| > beta + c, while the master moves too, and releases once |tau| has
stayed <= beta for RELEASE_AFTER_S. The RCM point moves at most a given distance in all
from where it was placed (a guard against a contact that is not the trocar).
Why and the measurements: docs/assumptions.md ("rcm-shift").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.clock import TIME_TOLERANCE_S
from controller.params import ControllerParams

# The lateral force the shift aims for, as a fraction of beta: below the release
# threshold beta, so that a shift that reaches its aim also releases.
TARGET_FRACTION_OF_BETA = 0.5
# How long |tau| must stay at or below beta before the module lets go: the eye's damped
# yield goes on after the tool stops, and a release at the first sample below beta left
# 170 mN on the sclera for good (above beta, below beta + c: nothing acts there).
RELEASE_AFTER_S = 0.2
# A shift shorter than this (mm) tells nothing of the stiffness: the sensor's 10 mN
# resolution is 5 % of the force change it makes on a 2 N/mm trocar.
MIN_MEASURED_SHIFT_MM = 0.02
# The estimate stays within [1/4, 4] x the prior.
STIFFNESS_RANGE = (0.25, 4.0)
# A secant above the estimate is taken whole; one below it only within this factor, and
# smoothed. The eye turning under the tool (or slipping) adds force that the shift did
# not take away, so a secant it spoils reads low, and a low estimate is the one that
# overshoots; a high one shifts more slowly.
SECANT_GATE = 2.0
# How much of a secant below the estimate the estimate takes (a low-pass).
STIFFNESS_SMOOTHING = 0.3

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ShiftState:
    """What the module carries from step to step.

    active: shifting (from |tau| > beta + c until |tau| <= beta for RELEASE_AFTER_S).
    below_beta_s: how long |tau| has been at or below beta while active.
    stiffness_mN_per_mm: the trocar's lateral stiffness, as estimated.
    force_mN: the lateral force (base frame) when the last shift was commanded.
    shift_mm: that shift (base frame); None when the last step made none.
    measurable: that shift was the only motion commanded on its step (the master did
        not turn the tool), so that the force's change measures the stiffness.
    offset_mm: how far the RCM point has moved in all from where it was placed.
    """

    active: bool
    stiffness_mN_per_mm: float
    below_beta_s: float = 0.0
    force_mN: Vec3 | None = None
    shift_mm: Vec3 | None = None
    measurable: bool = False
    offset_mm: Vec3 = (0.0, 0.0, 0.0)

    @classmethod
    def initial(cls, prior_stiffness_mN_per_mm: float) -> ShiftState:
        """At a newly placed RCM point, the estimate at the prior."""
        return cls(False, prior_stiffness_mN_per_mm)

    def released(self) -> ShiftState:
        """Inactive, no shift on record; the stiffness estimate and the offset kept (a
        held step, a change of strategy or mode: the module starts again only above
        beta + c)."""
        return ShiftState(False, self.stiffness_mN_per_mm, offset_mm=self.offset_mm)

    def restarted(self, prior_stiffness_mN_per_mm: float) -> ShiftState:
        """Released, the estimate back at `prior_stiffness_mN_per_mm`; the offset kept
        (the RCM point stays where it is)."""
        return ShiftState(False, prior_stiffness_mN_per_mm, offset_mm=self.offset_mm)

    def done(self, fraction: float) -> ShiftState:
        """The state with `fraction` of its last shift made (a supervisor's speed clamp
        scales the command), so that the next secant divides by the shift that was and
        the offset counts it."""
        if self.shift_mm is None or fraction == 1.0:
            return self
        made = tuple(fraction * d for d in self.shift_mm)
        return replace(self, shift_mm=made, offset_mm=tuple(
            o - d + m for o, d, m in zip(self.offset_mm, self.shift_mm, made, strict=True)))


def lateral(vector: Vec3, axis: Vec3) -> Vec3:
    """The part of `vector` perpendicular to the unit `axis`."""
    along = vector[0] * axis[0] + vector[1] * axis[1] + vector[2] * axis[2]
    return (vector[0] - along * axis[0], vector[1] - along * axis[1],
            vector[2] - along * axis[2])


def estimated_stiffness(state: ShiftState, force_mN: Vec3, prior_mN_per_mm: float) -> float:
    """The estimate after this step, from the secant -(dF . dx) / |dx|^2 of the last
    shift dx when that shift was measurable and long enough to measure: a secant above
    the estimate taken whole, one below it within SECANT_GATE and smoothed; kept within
    STIFFNESS_RANGE of the prior."""
    if state.shift_mm is None or state.force_mN is None or not state.measurable:
        return state.stiffness_mN_per_mm
    dx = state.shift_mm
    dx_sq = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]
    if dx_sq < MIN_MEASURED_SHIFT_MM * MIN_MEASURED_SHIFT_MM:
        return state.stiffness_mN_per_mm
    df = tuple(now - before for now, before in zip(force_mN, state.force_mN, strict=True))
    secant = -(df[0] * dx[0] + df[1] * dx[1] + df[2] * dx[2]) / dx_sq
    estimate = state.stiffness_mN_per_mm
    low, high = (prior_mN_per_mm * bound for bound in STIFFNESS_RANGE)
    if secant >= estimate:
        return min(secant, high)
    if secant < estimate / SECANT_GATE:
        return estimate
    return max(estimate + STIFFNESS_SMOOTHING * (secant - estimate), low)


def shift_velocity(state: ShiftState, tau_xyz_mN: Vec3, tau_norm_mN: float, axis: Vec3,
                   beta_mN: float, c_mN: float, prior_mN_per_mm: float,
                   time_constant_s: float, max_speed_mm_s: float, max_offset_mm: float,
                   step_s: float, master_still: bool) -> tuple[Vec3, ShiftState]:
    """The RCM point's lateral velocity (mm/s, base frame) for this step, and the state
    after it.

    The admittance dx/dt = (|F| - F_target) / (k time_constant_s), integrated by
    backward Euler against a spring k (the estimate): one step closes the fraction
    step_s / (time_constant_s + step_s) of the gap between the lateral force and its
    target. Implicit, so that a step long against the time constant does not overshoot
    a stiff contact; capped at max_speed_mm_s, and so that the offset stays within
    max_offset_mm (or, if it is beyond already, does not grow). master_still: no
    rotation is commanded on this step (its secant will measure the stiffness).
    """
    force = lateral(tau_xyz_mN, axis)
    stiffness = estimated_stiffness(state, force, prior_mN_per_mm)
    below_s = state.below_beta_s + step_s if tau_norm_mN <= beta_mN else 0.0
    active = tau_norm_mN > beta_mN + c_mN or (
        state.active and below_s < RELEASE_AFTER_S - TIME_TOLERANCE_S)
    if not active:
        below_s = 0.0
    magnitude = math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
    gap_mN = magnitude - TARGET_FRACTION_OF_BETA * beta_mN
    if not active or gap_mN <= 0.0:
        return (0.0, 0.0, 0.0), ShiftState(active, stiffness, below_s,
                                           offset_mm=state.offset_mm)
    fraction = step_s / (time_constant_s + step_s)
    length = min(fraction * gap_mN / stiffness, max_speed_mm_s * step_s) / magnitude
    offset = within_reach(state.offset_mm, (
        state.offset_mm[0] + force[0] * length, state.offset_mm[1] + force[1] * length,
        state.offset_mm[2] + force[2] * length), max_offset_mm)
    shift = (offset[0] - state.offset_mm[0], offset[1] - state.offset_mm[1],
             offset[2] - state.offset_mm[2])
    velocity = (shift[0] / step_s, shift[1] / step_s, shift[2] / step_s)
    return velocity, ShiftState(True, stiffness, below_s, force, shift, master_still, offset)


def within_reach(before_mm: Vec3, after_mm: Vec3, max_offset_mm: float) -> Vec3:
    """`after_mm`, brought back onto the sphere of radius max_offset_mm (or |before_mm|,
    if larger: a cap lowered below the offset holds the RCM point, it does not pull it
    back) when it lies outside it."""
    reach = max(max_offset_mm, math.sqrt(sum(b * b for b in before_mm)))
    norm = math.sqrt(sum(a * a for a in after_mm))
    if norm <= reach:
        return after_mm
    return (after_mm[0] * reach / norm, after_mm[1] * reach / norm, after_mm[2] * reach / norm)


def moved_rcm_point(rcm_point_mm: np.ndarray, velocity_mm_s: Vec3, step_s: float,
                    done_fraction: float = 1.0) -> np.ndarray:
    """The RCM point in use after a step that moved it at `velocity_mm_s`, of which a
    supervisor let `done_fraction` happen (its joint-speed clamp scales the command)."""
    if velocity_mm_s == (0.0, 0.0, 0.0):
        return rcm_point_mm
    return rcm_point_mm + (done_fraction * step_s) * np.array(velocity_mm_s)


def shift_after_change(state: ShiftState, params: ControllerParams, changes: dict[str, Any]
                       ) -> ShiftState:
    """The module's state after a parameter change: a new RCM depth places the RCM point
    anew (the offset starts again from zero); a new prior starts the estimate afresh; a
    new strategy or human-caused mode releases it."""
    if "rcm_depth_mm" in changes:
        state = replace(state.released(), offset_mm=(0.0, 0.0, 0.0))
    if "rcm_shift_stiffness_mN_per_mm" in changes:
        return state.restarted(params.rcm_shift_stiffness_mN_per_mm)
    if "strategy" in changes or "human_caused_mode" in changes:
        return state.released()
    return state
