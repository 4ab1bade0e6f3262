"""The motor-backend boundary: what the control loop, safety and calibration need from a motor driver.

``MotorBus`` (MIT mode) is the one implementation today. A moteus (CAN-FD, revolutions, kp/kd scales,
latched watchdog fault) or ODrive CANSimple (cyclic broadcasts, gains out of band) backend would implement
the same methods in SI joint units with its own lifecycle quirks behind them (``docs/reference/mit_motor_can.md`` §12).

Usage::

    def run(motors: MotorBackend) -> None:
        motors.enable()
        states = motors.cycle([MotorCommand.hold(q, kp, kd) for q in pose])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from minitaur_hil.can.motor_types import MotorBusStats, MotorCommand, MotorState


@runtime_checkable
class MotorBackend(Protocol):
    """Joint-side impedance control of a set of motors on one bus, one batched cycle per control step."""

    names: list[str]
    enabled: bool
    stats: MotorBusStats

    def cycle(self, commands: Sequence[MotorCommand]) -> list[MotorState]:
        """Send one command per motor and return every motor's state; never raises."""
        ...

    def states(self) -> list[MotorState]:
        """The latest state of every motor, ages as of now."""
        ...

    def damp(self, kd: float) -> list[MotorState]:
        """One cycle of pure damping."""
        ...

    def enable(self, timeout_s: float = ...) -> None:
        """Enter the motors' active mode safely; raise when a motor does not confirm."""
        ...

    def disable(self, kd: float = ..., damp_s: float = ..., timeout_s: float = ...) -> list[str]:
        """Damp, then leave the active mode; never raises; return the motors that did not confirm."""
        ...

    def zero(
        self,
        names: Sequence[str] | None = None,
        *,
        timeout_s: float = ...,
        tolerance_rad: float = ...,
        poll_s: float = ...,
    ) -> dict[str, float]:
        """Set the current position as zero, only while disabled, verified."""
        ...

    def close(self) -> None:
        """Leave the motors disabled; idempotent."""
        ...


if TYPE_CHECKING:
    from minitaur_hil.can.motor_bus import MotorBus

    def _mit_is_a_backend(bus: MotorBus) -> MotorBackend:
        return bus  # mypy checks here that MotorBus implements the boundary
