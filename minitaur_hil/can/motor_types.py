"""The value types of ``MotorBus``: joint-side commands and states, counters, the lifecycle error.

Re-exported by ``minitaur_hil.can.motor_bus``; import them from there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

FAULT_NAMES = {
    0: "ok",
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "phase-current unbalance",
}


class MotorBusError(RuntimeError):
    """A lifecycle step (enable, zero) could not be confirmed by every motor."""


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """Joint-side impedance command: rad, rad/s, N·m/rad, N·m·s/rad, N·m."""

    q: float = 0.0
    qd: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    tau: float = 0.0

    @staticmethod
    def limp() -> MotorCommand:
        return _LIMP

    @staticmethod
    def damping(kd: float) -> MotorCommand:
        return MotorCommand(kd=kd)

    @staticmethod
    def hold(q: float, kp: float, kd: float) -> MotorCommand:
        return MotorCommand(q=q, kp=kp, kd=kd)


_LIMP = MotorCommand()


@dataclass(frozen=True, slots=True)
class MotorState:
    """Joint-side state from the latest accepted reply. ``fresh``: it answered this cycle's command."""

    name: str
    q: float
    qd: float
    tau: float
    #: °C (per-motor scaling), None for 6-byte replies.
    temperature: float | None
    #: Firmware error code (0 = ok, see ``FAULT_NAMES``); 0 for 6-byte replies.
    fault: int
    age_s: float
    fresh: bool
    #: Motor-side unwrapped position (rad), before direction and offset.
    q_motor: float = 0.0
    #: Host monotonic receive time (s) of the reply; -inf before the first.
    t_rx: float = -math.inf

    @property
    def fault_name(self) -> str:
        return FAULT_NAMES.get(self.fault, f"unknown ({self.fault})")


@dataclass
class MotorBusStats:
    """Counters since construction. ``missing`` counts motors without a reply by a cycle's deadline."""

    cycles: int = 0
    sent: int = 0
    replies: int = 0
    missing: int = 0
    late: int = 0
    duplicate: int = 0
    bad_dlc: int = 0
    wrong_motor_id: int = 0
    implausible: int = 0
    unknown_id: int = 0
    error_frames: int = 0
    imu_frames: int = 0
    send_errors: int = 0
    recv_errors: int = 0
    invalid_commands: int = 0
    tap_errors: int = 0
    after_send_errors: int = 0
    missing_by_motor: dict[str, int] = field(default_factory=dict)
    #: Seconds from the first send to the last reply (or the deadline) of the latest cycle.
    last_round_trip_s: float = 0.0

    def bad_input(self) -> int:
        """All frames that were rejected or unexpected."""
        return (
            self.bad_dlc
            + self.wrong_motor_id
            + self.implausible
            + self.unknown_id
            + self.error_frames
            + self.duplicate
        )
