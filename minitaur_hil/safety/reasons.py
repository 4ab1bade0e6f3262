"""Reason codes: why a safety watchdog tripped or an episode ended, and whether that is an MDP terminal state.

A *terminal* reason is a property of the robot's state (it fell, it folded a leg): the learner must not bootstrap
past it. Every other reason (time limit, a lost sensor, the operator, a host problem) says nothing about the
state, so the transition is a truncation and the learner bootstraps (docs/DESIGN.md §5: terminal vs time-limit).
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["ReasonCode"]


class ReasonCode(StrEnum):
    """Stable string codes; they appear in logs, StepRecords, MCAP /safety messages and the reset prompt."""

    FALL_TILT = "fall_tilt"  # |roll| or |pitch| beyond the fall limits (IMU)
    FALL_HEIGHT = "fall_height"  # mocap base height below the minimum
    ROLL_LIMIT = "roll_limit"  # hard roll limit, every mode
    JOINT_LIMIT = "joint_limit"  # a measured motor angle outside the joint limits (+ margin)
    COMMAND_LIMIT = "command_limit"  # a command outside the joint limits (a bug upstream: never sent)
    COMMAND_RATE = "command_rate"  # commanded motor speed above the limit
    MOTOR_FAULT = "motor_fault"  # non-zero firmware error code
    MOTOR_TEMPERATURE = "motor_temperature"
    CAN_TIMEOUT = "can_timeout"  # consecutive missed replies of one motor
    IMU_TIMEOUT = "imu_timeout"
    MOCAP_STALE = "mocap_stale"  # no pose, or a pose too old
    MOCAP_UNTRACKED = "mocap_untracked"  # consecutive untracked poses
    WORKSPACE = "workspace"  # base outside the x/y box
    OVERRUN_STREAK = "overrun_streak"  # consecutive loop overruns
    LINK_LOSS = "link_loss"  # learner/mocap link silent
    OPERATOR_STOP = "operator_stop"  # Ctrl-C, SIGTERM, a key
    NON_FINITE = "non_finite"  # NaN/inf in a sensor value or a policy output
    EXCEPTION = "exception"  # an exception anywhere in the loop
    TIME_LIMIT = "time_limit"  # not a trip: the episode reached max_steps

    @property
    def terminal(self) -> bool:
        """True when the episode ends in an absorbing MDP state (no bootstrapping)."""
        return self in _TERMINAL

    @property
    def is_trip(self) -> bool:
        return self is not ReasonCode.TIME_LIMIT


_TERMINAL = frozenset(
    {ReasonCode.FALL_TILT, ReasonCode.FALL_HEIGHT, ReasonCode.ROLL_LIMIT, ReasonCode.JOINT_LIMIT}
)
