"""The emulated Xsens MTi-600-style CAN IMU (the device side of ``minitaur_hil.can.imu``).

Usage (re-exported by ``minitaur_hil.can.devices``)::

    imu = EmulatedImu()
    imu.set_measured(roll, pitch, roll_rate, pitch_rate, t_sample)   # rad, rad/s, s
    for msg in imu.frames(): bus.send(msg)                           # or DeviceHost.send_imu()
"""

from __future__ import annotations

import math
import struct

import can

from minitaur_hil.can.config import ImuConfig


def _std(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


class EmulatedImu:
    """An Xsens MTi-600-style CAN IMU: SampleTime, EulerAngles, RateOfTurn and StatusWord frames."""

    def __init__(self, config: ImuConfig | None = None) -> None:
        self.config = config or ImuConfig()
        order = ">" if self.config.byte_order == "big" else "<"
        self._s3 = struct.Struct(order + "hhh")
        self._u32 = struct.Struct(order + "I")
        self.roll = self.pitch = self.yaw = 0.0
        self.roll_rate = self.pitch_rate = self.yaw_rate = 0.0
        self.t_sample = 0.0
        self.filter_valid = True
        #: Fault knobs: no frames at all, or this many samples dropped.
        self.silent = False
        self.drop_next = 0

    def set_measured(
        self,
        roll: float,
        pitch: float,
        roll_rate: float,
        pitch_rate: float,
        t_sample: float,
        *,
        yaw: float = 0.0,
        yaw_rate: float = 0.0,
        filter_valid: bool = True,
    ) -> None:
        """Attitude (rad), body-frame rates (rad/s) and the sample time (s, sim time in the emulator)."""
        self.roll, self.pitch, self.yaw = roll, pitch, yaw
        self.roll_rate, self.pitch_rate, self.yaw_rate = roll_rate, pitch_rate, yaw_rate
        self.t_sample = t_sample
        self.filter_valid = filter_valid

    def frames(self) -> list[can.Message]:
        """One sample as CAN frames, quantised to the device LSBs and saturated at int16."""
        if self.silent:
            return []
        if self.drop_next > 0:
            self.drop_next -= 1
            return []
        c = self.config
        deg = 128.0 * 180.0 / math.pi  # LSB 2^-7 degree
        rad = 512.0  # LSB 2^-9 rad/s
        # Nearest tick, not truncation: sim times lie on the 0.1 ms grid, and 2.74 s is 2.7399999... in binary, so
        # truncating would shift every stamp by a tick depending on how long the emulator has run.
        ticks = round(self.t_sample * 1e4) & 0xFFFFFFFF
        status = 0x1 | (0x2 if self.filter_valid else 0)
        return [
            _std(c.sample_time_id, self._u32.pack(ticks)),
            _std(
                c.euler_id, self._s3.pack(_i16(self.roll * deg), _i16(self.pitch * deg), _i16(self.yaw * deg))
            ),
            _std(
                c.rate_id,
                self._s3.pack(
                    _i16(self.roll_rate * rad), _i16(self.pitch_rate * rad), _i16(self.yaw_rate * rad)
                ),
            ),
            _std(c.status_id, self._u32.pack(status)),
        ]


def _i16(x: float) -> int:
    if math.isnan(x):  # the device has no such value; send 0 rather than crash the host thread
        return 0
    return max(-32768, min(32767, round(x)))
