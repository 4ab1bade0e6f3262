"""The robot's I/O as the control side sees it: arrays in, arrays out, one call per bus cycle.

The control loop, the supervisor and SafeStop depend only on these protocols. ``control.devices`` adapts the
drivers' ``MotorBus`` / ``Imu`` and a ``MocapSource`` to them (one adapter, so the driver API can change in one
place), and tests may drive the same code against the emulator through those adapters.

All angles are joint side (direction and offset applied by the drivers), motor order is the leg model's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["ImuIO", "ImuReading", "MocapIO", "MotorIO", "MotorReadings", "PoseReading"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class MotorReadings:
    """One bus cycle's replies, 8 motors. Entries of motors that did not reply are NaN / stale."""

    q: FloatArray
    qd: FloatArray
    tau: FloatArray
    temperature: FloatArray
    fault: tuple[int, ...]
    fresh: tuple[bool, ...]

    @property
    def all_fresh(self) -> bool:
        return all(self.fresh)


@dataclass(frozen=True, slots=True)
class ImuReading:
    roll: float
    pitch: float
    roll_rate: float
    pitch_rate: float
    t_sample: float  # the IMU's sample time (sim time in the emulator), s
    age_s: float | None  # None: nothing received yet
    fresh: bool


@dataclass(frozen=True, slots=True)
class PoseReading:
    """The latest mocap pose of the robot base (Z-up world, m)."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    tracked: bool
    t_mocap: float | None  # mocap server time (sim time in the emulator)
    t_receive: float  # local monotonic receive time
    frame: int


class MotorIO(Protocol):
    """The 8 motors of one robot. ``cycle`` sends one MIT command per motor and returns the replies."""

    def enable(self) -> None:
        """Enter motor mode with zero gains, confirmed by every motor's reply; raises (any Exception) if not."""
        ...

    def disable(self) -> tuple[bool, ...]:
        """Exit motor mode; per motor: the exit was confirmed by its reply."""
        ...

    def cycle(self, q_des: FloatArray, kp: float, kd: float) -> MotorReadings:
        """One command (q_des, qd = 0, kp, kd, tau = 0) per motor, then collect every reply by the deadline."""
        ...


class ImuIO(Protocol):
    def latest(self) -> ImuReading: ...


class MocapIO(Protocol):
    def latest(self) -> PoseReading | None: ...
