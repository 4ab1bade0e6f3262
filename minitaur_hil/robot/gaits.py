"""Scripted open-loop gaits as policies: what the reward and the emulator are checked against.

A gait is a ``policy(policy_input) -> action`` that ignores its input and counts its own steps, so it runs
through exactly the path a learned policy does (the control loop, the leg model, CAN, mocap). Actions are in
the leg model's units (swing and extension per leg, 1 = ``legs.swing_scale_rad`` / ``extension_scale_rad``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["OpenLoopTrot", "Stand"]

FloatArray = NDArray[np.float64]

#: Leg order of the action (robot.legs): FL, BL, FR, BR. A trot moves the diagonal pairs FL+BR and BL+FR.
TROT_PHASE = np.array([0.0, math.pi, math.pi, 0.0])


class Stand:
    """Action 0 every step: the nominal pose."""

    def __call__(self, policy_input: FloatArray) -> FloatArray:
        return np.zeros(8)


@dataclass
class OpenLoopTrot:
    """swing_i = s·sin(ωt + φ_i), extension_i = e·cos(ωt + φ_i + δ), ramped in over ``ramp_s``.

    Positive swing moves the toe backward, so with the extension lagging the swing (δ < 0) each foot pushes
    back while extended (stance) and comes forward while retracted (swing). The defaults (full amplitude, 2.5 Hz,
    δ = −π/4) walk: 0.56 m/s upright in the emulator through the full CAN + NatNet path (README, "The MDP");
    half the amplitude does not lift the feet (the legs sag about 0.33 rad under the body at the paper's gains).

    :param frequency_hz: stride frequency.
    :param swing: swing amplitude, action units.
    :param extension: extension amplitude, action units.
    :param lag_rad: δ, the extension's phase relative to the swing.
    :param policy_hz: the rate the policy is called at (one call = one step).
    """

    frequency_hz: float = 2.5
    swing: float = 1.0
    extension: float = 1.0
    lag_rad: float = -math.pi / 4
    ramp_s: float = 0.5
    policy_hz: float = 50.0
    step: int = 0

    def __call__(self, policy_input: FloatArray) -> FloatArray:
        t = self.step / self.policy_hz
        self.step += 1
        ramp = min(1.0, t / self.ramp_s) if self.ramp_s > 0 else 1.0
        theta = 2.0 * math.pi * self.frequency_hz * t + TROT_PHASE
        action = np.empty(8)
        action[:4] = ramp * self.swing * np.sin(theta)
        action[4:] = ramp * self.extension * np.cos(theta + self.lag_rad)
        return np.clip(action, -1.0, 1.0)
