"""Leg model: policy action ↔ swing/extension ↔ the 8 motor angles, plus smoothing and limits.

Convention (the pybullet "new generation" leg model, docs/reference/minitaur_sim.md §10; chosen because its nominal pose and
scales are those of the 112-d history env the paper's set-up used):

* Motors 0..7 are FL-L, FL-R, BL-L, BL-R, FR-L, FR-R, BR-L, BR-R; leg i ∈ {FL, BL, FR, BR} = {0, 1, 2, 3} owns
  motors 2i and 2i+1. All angles are *joint side, direction corrected* (the drivers apply each motor's direction
  and offset), so both motors of a leg read the same angle when the leg points straight down.
* ``m[2i] = ext_i − s_i·swing_i`` and ``m[2i+1] = ext_i + s_i·swing_i`` with ``s_i = (−1)^(i//2)`` (+1 for the
  left legs FL, BL; −1 for the right legs FR, BR). Inverse: ``ext_i = (m[2i] + m[2i+1]) / 2``,
  ``swing_i = s_i·(m[2i+1] − m[2i]) / 2``. Extension is the mean motor angle (leg length); positive swing moves
  the toe backward.
* Action layout ``a ∈ [−1, 1]^8 = [swing FL, BL, FR, BR, extension FL, BL, FR, BR]`` (the pybullet leg-pose
  vector), ``swing_i = nominal_swing + swing_scale·a[i]``, ``ext_i = nominal_extension + extension_scale·a[4+i]``.
  Defaults: nominal swing 0, extension 2.0 rad, scales 0.5 rad (the extended env's ``action_scale``).

Commands then pass through :class:`CommandShaper`: action smoothing during the first ``smoothing_episodes``
episodes (a first-order low-pass on the motor targets whose weight fades linearly from ``smoothing_initial`` to 0;
the paper does not state its filter), a rate limit (``max_rate_rad_s``) against the last command, and finally the
joint limits, so that every command that reaches the bus lies inside ``[joint_min_rad, joint_max_rad]``. The
observation history and the replay see the policy's raw action, never the shaped one.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.config import LegConfig

__all__ = [
    "LEG_NAMES",
    "MOTOR_NAMES",
    "NUM_LEGS",
    "NUM_MOTORS",
    "CommandShaper",
    "LegModel",
    "smoothing_weight",
]

NUM_LEGS = 4
NUM_MOTORS = 8
LEG_NAMES = ("FL", "BL", "FR", "BR")
MOTOR_NAMES = ("FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R")
FRONT_LEGS = (0, 2)

FloatArray = NDArray[np.float64]

# s_i = (−1)^(i//2): +1 for FL, BL and −1 for FR, BR.
_SIDE_SIGN = np.array([1.0, 1.0, -1.0, -1.0])


class LegModel:
    """Pure conversions between actions, leg poses (swing, extension) and motor angles. No state."""

    def __init__(self, config: LegConfig | None = None) -> None:
        self.config = config or LegConfig()

    def action_to_leg_pose(self, action: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Swing and extension (rad, 4 each) for an action in [−1, 1]^8 (values outside are clipped)."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(NUM_MOTORS), -1.0, 1.0)
        cfg = self.config
        swing = cfg.nominal_swing_rad + cfg.swing_scale_rad * a[:NUM_LEGS]
        extension = cfg.nominal_extension_rad + cfg.extension_scale_rad * a[NUM_LEGS:]
        return swing, extension

    @staticmethod
    def leg_pose_to_motor_angles(swing: FloatArray, extension: FloatArray) -> FloatArray:
        """The 8 motor angles for 4 swings and 4 extensions."""
        offset = _SIDE_SIGN * np.asarray(swing, dtype=np.float64)
        motors = np.empty(NUM_MOTORS)
        motors[0::2] = np.asarray(extension, dtype=np.float64) - offset
        motors[1::2] = np.asarray(extension, dtype=np.float64) + offset
        return motors

    @staticmethod
    def motor_angles_to_leg_pose(motor_angles: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Swing and extension (4 each) of measured or commanded motor angles."""
        m = np.asarray(motor_angles, dtype=np.float64).reshape(NUM_MOTORS)
        extension = (m[0::2] + m[1::2]) / 2.0
        swing = _SIDE_SIGN * (m[1::2] - m[0::2]) / 2.0
        return swing, extension

    def action_to_motor_angles(self, action: FloatArray) -> FloatArray:
        """Unshaped motor targets for an action (no smoothing, no limits)."""
        return self.leg_pose_to_motor_angles(*self.action_to_leg_pose(action))

    def nominal_motor_angles(self) -> FloatArray:
        """The standing pose: every leg at the nominal swing and extension (action 0)."""
        return self.action_to_motor_angles(np.zeros(NUM_MOTORS))

    def clip_to_joint_limits(self, motor_angles: FloatArray) -> FloatArray:
        return np.clip(motor_angles, self.config.joint_min_rad, self.config.joint_max_rad)


def smoothing_weight(episode_index: int, config: LegConfig) -> float:
    """Low-pass weight on the previous target for an episode: ``smoothing_initial`` fading linearly to 0.

    Episode 0 gets the full weight; episode ``smoothing_episodes`` and later get none.
    """
    if config.smoothing_episodes <= 0 or episode_index >= config.smoothing_episodes:
        return 0.0
    return config.smoothing_initial * (1.0 - max(episode_index, 0) / config.smoothing_episodes)


class CommandShaper:
    """Per-episode state turning actions into safe motor targets: smoothing → rate limit → joint limits.

    Call :meth:`reset` at the start of every episode with the commanded pose the episode starts from.
    """

    def __init__(self, legs: LegModel, policy_period_s: float) -> None:
        if policy_period_s <= 0:
            raise ValueError(f"policy_period_s must be > 0, got {policy_period_s}")
        self.legs = legs
        self.period_s = policy_period_s
        self.weight = 0.0
        self._filtered = legs.nominal_motor_angles()
        self._last_command = self._filtered.copy()
        #: Policy steps in this episode whose command the rate limit or joint limits changed.
        self.rate_limited_steps = 0
        self.joint_limited_steps = 0

    def reset(self, episode_index: int, start_angles: FloatArray) -> None:
        """Start an episode from ``start_angles`` (the last command sent, usually the nominal pose)."""
        start = self.legs.clip_to_joint_limits(np.asarray(start_angles, dtype=np.float64).reshape(NUM_MOTORS))
        self.weight = smoothing_weight(episode_index, self.legs.config)
        self._filtered = start.copy()
        self._last_command = start.copy()
        self.rate_limited_steps = 0
        self.joint_limited_steps = 0

    @property
    def last_command(self) -> FloatArray:
        return self._last_command.copy()

    def shape(self, action: FloatArray) -> FloatArray:
        """Motor targets for one policy step, inside the joint limits and the rate limit."""
        target = self.legs.action_to_motor_angles(action)
        self._filtered = self.weight * self._filtered + (1.0 - self.weight) * target
        max_step = self.legs.config.max_rate_rad_s * self.period_s
        delta = self._filtered - self._last_command
        limited = self._last_command + np.clip(delta, -max_step, max_step)
        if np.any(np.abs(delta) > max_step):
            self.rate_limited_steps += 1
        clipped = self.legs.clip_to_joint_limits(limited)
        if np.any(clipped != limited):
            self.joint_limited_steps += 1
        self._last_command = clipped
        return clipped.copy()
