"""Named MIT-protocol range sets (P/V/T/KP/KD) and the field types the calibration models share."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated, Self

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"must be a finite number (got {value})")
    return value


FiniteFloat = Annotated[float, AfterValidator(_finite)]


class Frozen(BaseModel):
    """Immutable, and unknown keys are errors (a misspelt key must not silently default)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False)


class RangeSet(Frozen):
    """MIT-protocol value ranges of one firmware: what a raw 0..2^n-1 field spans, in SI units."""

    p_min: FiniteFloat = Field(description="position range lower end, rad")
    p_max: FiniteFloat = Field(description="position range upper end, rad")
    v_min: FiniteFloat = Field(description="velocity range lower end, rad/s")
    v_max: FiniteFloat = Field(description="velocity range upper end, rad/s")
    t_min: FiniteFloat = Field(description="torque range lower end, N·m")
    t_max: FiniteFloat = Field(description="torque range upper end, N·m")
    kp_max: FiniteFloat = Field(default=500.0, gt=0.0, description="kp range upper end (lower is 0), N·m/rad")
    kd_max: FiniteFloat = Field(default=5.0, gt=0.0, description="kd range upper end (lower is 0), N·m·s/rad")

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        for low, high in (("p_min", "p_max"), ("v_min", "v_max"), ("t_min", "t_max")):
            if getattr(self, low) >= getattr(self, high):
                raise ValueError(f"{low} ({getattr(self, low)}) must be below {high} ({getattr(self, high)})")
        return self


# Vendor ranges (docs/reference/mit_motor_can.md §6, CubeMars manual V1.0.8). Firmware versions differ: a motor whose
# firmware uses other ranges gets its own named set in the file's [range_sets] table.
BUILTIN_RANGE_SETS: Mapping[str, RangeSet] = {
    "mit-default": RangeSet(p_min=-12.5, p_max=12.5, v_min=-50.0, v_max=50.0, t_min=-18.0, t_max=18.0),
    "ak10-9": RangeSet(p_min=-12.5, p_max=12.5, v_min=-50.0, v_max=50.0, t_min=-65.0, t_max=65.0),
    "ak60-6": RangeSet(p_min=-12.5, p_max=12.5, v_min=-45.0, v_max=45.0, t_min=-15.0, t_max=15.0),
    "ak70-10": RangeSet(p_min=-12.5, p_max=12.5, v_min=-50.0, v_max=50.0, t_min=-25.0, t_max=25.0),
    "ak80-6": RangeSet(p_min=-12.5, p_max=12.5, v_min=-76.0, v_max=76.0, t_min=-12.0, t_max=12.0),
    "ak80-9": RangeSet(p_min=-12.5, p_max=12.5, v_min=-50.0, v_max=50.0, t_min=-18.0, t_max=18.0),
    "ben-katz": RangeSet(p_min=-12.5, p_max=12.5, v_min=-65.0, v_max=65.0, t_min=-18.0, t_max=18.0),
}
