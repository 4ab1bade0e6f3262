"""The 12-d observation and the 112-d history input of the policy (docs/reference/minitaur_sim.md §9, the paper).

``o_t = [roll, pitch, roll rate, pitch rate, m0 … m7]`` (the reactive/extended env order, :data:`OBS_NAMES`), angles
in rad, rates in rad/s, motor angles joint side and direction corrected (robot.legs).

``x_t = [o_t | o_{t−1} … o_{t−5} | a_{t−1} … a_{t−5}]`` = 12 + 60 + 40 = 112, history newest first. At an episode
start the missing past observations repeat ``o_0`` and the missing past actions are zeros, as in the reference
env. Stored actions are the policy's raw actions in [−1, 1] (the reference env stores them ×0.5; our leg model
applies the scale instead, so the network sees the same numbers either way up to that factor).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ACT_DIM",
    "HISTORY_LENGTH",
    "INPUT_DIM",
    "MOTOR_COLUMNS",
    "OBS_DIM",
    "OBS_NAMES",
    "ROLL_COLUMN",
    "ObservationHistory",
    "make_observation",
]

OBS_DIM = 12
ACT_DIM = 8
HISTORY_LENGTH = 5
INPUT_DIM = OBS_DIM + HISTORY_LENGTH * (OBS_DIM + ACT_DIM)  # 112
OBS_NAMES = ("roll", "pitch", "roll_rate", "pitch_rate", *(f"motor_{i}" for i in range(8)))
#: Where the reward's inputs sit in an observation (derived from OBS_NAMES, so the two cannot disagree).
ROLL_COLUMN = OBS_NAMES.index("roll")
MOTOR_COLUMNS = slice(OBS_NAMES.index("motor_0"), OBS_NAMES.index("motor_7") + 1)

FloatArray = NDArray[np.float64]


def make_observation(
    roll: float, pitch: float, roll_rate: float, pitch_rate: float, motor_angles: FloatArray
) -> FloatArray:
    """One 12-d observation from IMU angles/rates and the 8 motor angles."""
    obs = np.empty(OBS_DIM)
    obs[0:4] = (roll, pitch, roll_rate, pitch_rate)
    obs[MOTOR_COLUMNS] = np.asarray(motor_angles, dtype=np.float64).reshape(ACT_DIM)
    return obs


class ObservationHistory:
    """Builds the 112-d policy input step by step. ``reset(o_0)`` at each episode start, then per step
    ``push(action_taken, o_next)``; :meth:`policy_input` is the input for the current step."""

    def __init__(self, history_length: int = HISTORY_LENGTH) -> None:
        if history_length < 0:
            raise ValueError(f"history_length must be >= 0, got {history_length}")
        self.history_length = history_length
        self._obs: deque[FloatArray] = deque(maxlen=history_length + 1)
        self._actions: deque[FloatArray] = deque(maxlen=max(history_length, 1))

    @property
    def input_dim(self) -> int:
        return OBS_DIM + self.history_length * (OBS_DIM + ACT_DIM)

    def reset(self, first_obs: FloatArray) -> FloatArray:
        """Start an episode with ``o_0``; returns its policy input."""
        obs = self._check(first_obs, OBS_DIM, "observation")
        self._obs.clear()
        self._actions.clear()
        for _ in range(self.history_length + 1):
            self._obs.append(obs.copy())
        for _ in range(self.history_length):
            self._actions.append(np.zeros(ACT_DIM))
        return self.policy_input()

    def push(self, action: FloatArray, next_obs: FloatArray) -> FloatArray:
        """Record the action taken at this step and the observation that followed; returns the next input."""
        if not self._obs:
            raise RuntimeError("ObservationHistory.push before reset")
        if self.history_length > 0:
            self._actions.appendleft(self._check(action, ACT_DIM, "action").copy())
        self._obs.appendleft(self._check(next_obs, OBS_DIM, "observation").copy())
        return self.policy_input()

    @property
    def current_obs(self) -> FloatArray:
        return self._obs[0].copy()

    def policy_input(self) -> FloatArray:
        """``[o_t | o_{t−1} … o_{t−H} | a_{t−1} … a_{t−H}]``, newest first."""
        if not self._obs:
            raise RuntimeError("ObservationHistory.policy_input before reset")
        parts = list(self._obs)
        if self.history_length > 0:
            parts.extend(self._actions)
        return np.concatenate(parts)

    @staticmethod
    def _check(value: FloatArray, size: int, what: str) -> FloatArray:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
        if array.shape != (size,):
            raise ValueError(f"{what} must have {size} values, got {array.shape[0]}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{what} contains NaN or inf: {array}")
        return array
