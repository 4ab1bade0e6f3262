"""CAN bus budget: bits per classic frame, cycle time, bus load and the highest control rate.

Usage::

    b = motor_bus_budget(rate_hz=500, bitrate=1_000_000, motors=8, reply_len=8, imu_rate_hz=100)
    b.load, b.cycle_time_s, b.max_rate_hz(0.7), b.over(0.7)

Worst-case bit counts (standard IDs: 47 + 8n + floor((33 + 8n) / 4), ``docs/reference/can_bus_budget.md`` §1): 135 bits for
an 8-byte frame, 115 for 6 bytes. No host or adapter latency is included.
"""

from __future__ import annotations

from dataclasses import dataclass


def frame_bits(dlc: int, *, extended: bool = False, worst_case: bool = True) -> int:
    """Bits on the wire for one classic CAN data frame, including stuff bits when ``worst_case``."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {dlc}")
    stuffed_region = (54 if extended else 34) + 8 * dlc  # SOF .. end of CRC
    unstuffed = stuffed_region + 13  # CRC delimiter, ACK, EOF, interframe space
    return unstuffed + ((stuffed_region - 1) // 4 if worst_case else 0)


@dataclass(frozen=True)
class BudgetLine:
    what: str
    frames_per_s: float
    bits_per_frame: int

    @property
    def bits_per_s(self) -> float:
        return self.frames_per_s * self.bits_per_frame


@dataclass(frozen=True)
class BusBudget:
    bitrate: int
    rate_hz: float
    lines: tuple[BudgetLine, ...]
    #: Bits of the frames that belong to one control cycle (commands + replies).
    cycle_bits: int

    @property
    def load(self) -> float:
        """Fraction of the bus used (1.0 = saturated)."""
        return sum(line.bits_per_s for line in self.lines) / self.bitrate

    @property
    def cycle_time_s(self) -> float:
        return self.cycle_bits / self.bitrate

    def max_rate_hz(self, ceiling: float) -> float:
        """Highest control rate whose total load stays at ``ceiling`` (other traffic kept as it is)."""
        other = sum(line.bits_per_s for line in self.lines) - self.rate_hz * self.cycle_bits
        return max(0.0, (ceiling * self.bitrate - other) / self.cycle_bits)

    def over(self, ceiling: float) -> bool:
        return self.load > ceiling


def motor_bus_budget(
    rate_hz: float,
    bitrate: int = 1_000_000,
    motors: int = 8,
    reply_len: int = 8,
    imu_rate_hz: float = 0.0,
    imu_frames: tuple[int, ...] = (4, 6, 6, 4),
) -> BusBudget:
    """Load of ``motors`` MIT motors (one 8-byte command + one reply each per cycle) plus an IMU.

    :param imu_frames: DLC of each IMU frame per sample (default SampleTime, EulerAngles, RateOfTurn,
        StatusWord: what ``EmulatedImu`` sends).
    """
    if rate_hz <= 0 or bitrate <= 0:
        raise ValueError("rate and bit rate must be positive")
    cmd, rep = frame_bits(8), frame_bits(reply_len)
    lines = [
        BudgetLine(f"{motors} commands (8 B)", motors * rate_hz, cmd),
        BudgetLine(f"{motors} replies ({reply_len} B)", motors * rate_hz, rep),
    ]
    for dlc in sorted(set(imu_frames)):
        n = imu_frames.count(dlc)
        if imu_rate_hz > 0:
            lines.append(BudgetLine(f"IMU {n} x {dlc} B", n * imu_rate_hz, frame_bits(dlc)))
    return BusBudget(bitrate, rate_hz, tuple(lines), motors * (cmd + rep))
