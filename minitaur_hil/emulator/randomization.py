"""Domain randomisation: physical parameters drawn per episode (per reset) from a seeded generator.

Each range is ``(low, high)``; a range with low == high is a fixed value, and ``RandomizationRanges()`` with
``enabled=False`` (the default) gives the nominal robot. The v0 Minitaur env's randomiser used ±20 % masses,
14.8–16.8 V battery, 0–0.01 viscous damping and 0.8–1.5 foot friction (``docs/reference/minitaur_sim.md`` §11); those are
the values of :meth:`RandomizationRanges.minitaur_v0`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, model_validator

from minitaur_hil.emulator.motor_model import NOMINAL_VOLTAGE_V, MotorParameters

Range = tuple[float, float]


class RandomizationRanges(BaseModel):
    """Ranges to draw from at each reset (relative scales are multipliers of the URDF value)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = False
    base_mass_scale: Range = (1.0, 1.0)
    leg_mass_scale: Range = (1.0, 1.0)
    foot_friction: Range = (1.0, 1.0)
    battery_voltage_v: Range = (NOMINAL_VOLTAGE_V, NOMINAL_VOLTAGE_V)
    viscous_damping: Range = (0.0, 0.0)
    motor_strength: Range = (1.0, 1.0)
    observation_latency_s: Range = (0.0, 0.0)
    pd_latency_s: Range = (0.003, 0.003)

    @model_validator(mode="after")
    def _ordered(self) -> RandomizationRanges:
        for name in type(self).model_fields:
            value = getattr(self, name)
            if isinstance(value, tuple) and not (math.isfinite(value[0]) and value[0] <= value[1]):
                raise ValueError(f"{name}: (low, high) with low <= high, got {value}")
        return self

    @classmethod
    def minitaur_v0(cls) -> RandomizationRanges:
        """The ranges of pybullet's v0 ``MinitaurEnvRandomizer`` (plus ±10 % motor strength)."""
        return cls(
            enabled=True,
            base_mass_scale=(0.8, 1.2),
            leg_mass_scale=(0.8, 1.2),
            foot_friction=(0.8, 1.5),
            battery_voltage_v=(14.8, 16.8),
            viscous_damping=(0.0, 0.01),
            motor_strength=(0.9, 1.1),
        )


@dataclass(frozen=True)
class PhysicsVariation:
    """One draw: the parameters a reset applies to the world."""

    base_mass_scale: float = 1.0
    leg_mass_scale: float = 1.0
    foot_friction: float = 1.0
    motor: MotorParameters = field(default_factory=MotorParameters)
    observation_latency_s: float = 0.0
    pd_latency_s: float = 0.003


def _draw(rng: np.random.Generator, r: Range) -> float:
    lo, hi = r
    return lo if lo == hi else float(rng.uniform(lo, hi))


def sample_variation(ranges: RandomizationRanges, rng: np.random.Generator) -> PhysicsVariation:
    """Draw one variation; with randomisation off, the low end of each range (the nominal values)."""
    if not ranges.enabled:
        return PhysicsVariation(
            base_mass_scale=ranges.base_mass_scale[0],
            leg_mass_scale=ranges.leg_mass_scale[0],
            foot_friction=ranges.foot_friction[0],
            motor=MotorParameters(
                battery_voltage_v=ranges.battery_voltage_v[0],
                viscous_damping=ranges.viscous_damping[0],
                strength=None if ranges.motor_strength[0] == 1.0 else np.full(8, ranges.motor_strength[0]),
            ),
            observation_latency_s=ranges.observation_latency_s[0],
            pd_latency_s=ranges.pd_latency_s[0],
        )
    lo, hi = ranges.motor_strength
    strength: NDArray[np.float64] = rng.uniform(lo, hi, size=8) if lo != hi else np.full(8, lo)
    return PhysicsVariation(
        base_mass_scale=_draw(rng, ranges.base_mass_scale),
        leg_mass_scale=_draw(rng, ranges.leg_mass_scale),
        foot_friction=_draw(rng, ranges.foot_friction),
        motor=MotorParameters(
            battery_voltage_v=_draw(rng, ranges.battery_voltage_v),
            viscous_damping=_draw(rng, ranges.viscous_damping),
            strength=strength,
        ),
        observation_latency_s=_draw(rng, ranges.observation_latency_s),
        pd_latency_s=_draw(rng, ranges.pd_latency_s),
    )
