"""The kinds of event the control loop emits, each with what its `data` holds.

An event of step k took effect before the sample of step k. The loop emits them, the
recorder stores them, replay shows them and re-simulation re-applies them; any kind may
also carry "source" (who asked: api, panel, keyboard, loop) and other notes.
"""

from __future__ import annotations

from enum import StrEnum


class EventKind(StrEnum):
    """An event's kind, as recorded (the value)."""

    # {"changes": {key: value, ...}, "params": {all after}}: Simulation.set_params (a bare
    # {key: value, ...} is read the same)
    PARAMS = "params"
    # {strategy, previous}: a strategy switch (Simulation.set_params(strategy=...))
    STRATEGY = "strategy"
    # {theta1_rad_s, theta2_rad_s, insertion_mm_s}: the operator's command from step k on;
    # "preset" names a preset started, "preset_ended" one that ended
    MASTER = "master"
    # {angle_rad, axis [3], duration_s}: Simulation.rotate_eye from the twin time of step
    # k; "scripted": true marks a scenario's own (re-simulation does not apply it again)
    EYE_ROTATION = "eye-rotation"
    # {}: emergency stop latched: from step k the plant is held (zero command, no learning)
    ESTOP = "estop"
    # {}: the stop is released (the operator's reset clears the supervisor's trips too)
    ESTOP_RESET = "estop-reset"
    # {from_step, from_t_s}: Simulation.reset() (step numbers and twin time restart at 0)
    RESET = "reset"
    # {}: Simulation.reset_learning()
    RESET_LEARNING = "reset-learning"
    # {paused}: the loop stopped or resumed stepping (no effect on the twin)
    PAUSE = "pause"
    # {reason, detail, what}: the supervisor latched a trip; the plant is held from step k
    SAFETY_TRIP = "safety-trip"
    # {reasons, detail}: a clamp of the command started acting
    SAFETY_CLAMP = "safety-clamp"
    # {cleared}: the supervisor's trips were cleared
    SAFETY_RESET = "safety-reset"
    # {connected, robot_session, detail}: a robot adapter's link changed
    PLANT_LINK = "plant-link"
