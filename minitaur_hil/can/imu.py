"""Host-side driver for the Xsens MTi-600-style CAN IMU: roll, pitch, roll rate, pitch rate, sample time.

The IMU usually shares the motor bus, and a bus has one reader: hand the ``Imu`` to ``MotorBus(..., imu=imu)``
and every IMU frame that ``cycle()`` reads is reflected in ``imu.latest()`` when ``cycle()`` returns. On a
bus of its own, give it the bus and call ``poll()``::

    imu = Imu(ImuConfig(), bus=open_bus("virtual:imu"))
    imu.poll(0.02)
    s = imu.latest()        # ImuSample(roll, pitch, roll_rate, pitch_rate, t_sample, age_s, fresh, ...)

Angles are radians, rates rad/s (body frame), ``t_sample`` seconds from the device's 100 µs counter,
``age_s`` seconds since the Euler frame was received (host monotonic clock). Malformed frames are counted in
``counters`` and never raise.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from minitaur_hil.can.config import ImuConfig

log = logging.getLogger(__name__)

_DEG_LSB = math.radians(2.0**-7)
_RAD_LSB = 2.0**-9


@dataclass(frozen=True, slots=True)
class ImuSample:
    """The latest IMU reading. ``fresh`` is False before the first sample and once it is older than
    ``ImuConfig.stale_after_s`` or the device reports its orientation filter invalid."""

    roll: float
    pitch: float
    roll_rate: float
    pitch_rate: float
    #: Device sample time (s) of the group the angles came with; None before a SampleTime frame.
    t_sample: float | None
    age_s: float
    fresh: bool
    yaw: float = 0.0
    yaw_rate: float = 0.0
    filter_valid: bool | None = None
    #: Host monotonic time (s) the Euler frame was received; -inf before the first one.
    t_rx: float = -math.inf


@dataclass
class ImuCounters:
    frames: int = 0
    euler: int = 0
    rate: int = 0
    sample_time: int = 0
    status: int = 0
    device_errors: int = 0
    bad_dlc: int = 0
    filter_invalid: int = 0


class Imu:
    """Decode the IMU's frames into the latest sample. Thread use: one reader thread calls ``handle``."""

    def __init__(
        self,
        config: ImuConfig | None = None,
        *,
        bus: can.BusABC | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or ImuConfig()
        self.bus = bus
        self.clock = clock
        self.counters = ImuCounters()
        order = ">" if self.config.byte_order == "big" else "<"
        self._s3 = struct.Struct(order + "hhh")
        self._u32 = struct.Struct(order + "I")
        c = self.config
        self._handlers: dict[int, Callable[[bytes | bytearray, float], None]] = {
            c.euler_id: self._euler,
            c.rate_id: self._rate,
            c.sample_time_id: self._sample_time,
            c.status_id: self._status,
            c.error_id: self._error,
        }
        self.ids = frozenset(self._handlers)
        self._roll = self._pitch = self._yaw = 0.0
        self._roll_rate = self._pitch_rate = self._yaw_rate = 0.0
        self._t_sample: float | None = None
        self._t_rx = -math.inf
        self._t_rx_rate = -math.inf
        self._filter_valid: bool | None = None
        self.last_device_error: int | None = None

    def handle(self, msg: can.Message, t_rx: float | None = None) -> bool:
        """Consume ``msg`` if it is an IMU frame; return whether it was. Never raises on bad data."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return False
        handler = self._handlers.get(msg.arbitration_id)
        if handler is None:
            return False
        self.counters.frames += 1
        handler(msg.data, self.clock() if t_rx is None else t_rx)
        return True

    def _euler(self, data: bytes | bytearray, t: float) -> None:
        if len(data) != 6:
            self.counters.bad_dlc += 1
            return
        r, p, y = self._s3.unpack(data)
        self._roll, self._pitch, self._yaw = r * _DEG_LSB, p * _DEG_LSB, y * _DEG_LSB
        self._t_rx = t
        self.counters.euler += 1

    def _rate(self, data: bytes | bytearray, t: float) -> None:
        if len(data) != 6:
            self.counters.bad_dlc += 1
            return
        x, y, z = self._s3.unpack(data)
        self._roll_rate, self._pitch_rate, self._yaw_rate = x * _RAD_LSB, y * _RAD_LSB, z * _RAD_LSB
        self._t_rx_rate = t
        self.counters.rate += 1

    def _sample_time(self, data: bytes | bytearray, t: float) -> None:
        if len(data) != 4:
            self.counters.bad_dlc += 1
            return
        self._t_sample = self._u32.unpack(data)[0] * 1e-4
        self.counters.sample_time += 1

    def _status(self, data: bytes | bytearray, t: float) -> None:
        if len(data) != 4:
            self.counters.bad_dlc += 1
            return
        valid = bool(self._u32.unpack(data)[0] & 0x2)
        if not valid:
            self.counters.filter_invalid += 1
        self._filter_valid = valid
        self.counters.status += 1

    def _error(self, data: bytes | bytearray, t: float) -> None:
        if len(data) != 1:
            self.counters.bad_dlc += 1
            return
        self.last_device_error = data[0]
        self.counters.device_errors += 1

    def latest(self) -> ImuSample:
        """The latest sample with its age; ``fresh`` needs both an Euler and a rate frame within the limit."""
        now = self.clock()
        age = now - self._t_rx
        fresh = (
            age <= self.config.stale_after_s
            and now - self._t_rx_rate <= self.config.stale_after_s
            and self._filter_valid is not False
        )
        return ImuSample(
            self._roll,
            self._pitch,
            self._roll_rate,
            self._pitch_rate,
            self._t_sample,
            age,
            fresh,
            self._yaw,
            self._yaw_rate,
            self._filter_valid,
            self._t_rx,
        )

    def poll(self, timeout: float = 0.0) -> int:
        """Read this IMU's own bus (standalone use only) for up to ``timeout`` s; return frames consumed."""
        if self.bus is None:
            raise RuntimeError("this Imu has no bus of its own; its frames come through MotorBus.cycle()")
        deadline = time.monotonic() + timeout
        consumed = 0
        for _ in range(100_000):  # bounded: a flooding bus cannot trap the caller
            remaining = max(0.0, deadline - time.monotonic())
            try:
                msg = self.bus.recv(timeout=remaining)
            except (can.CanError, OSError, ValueError) as exc:
                log.warning("imu: receive failed: %s", exc)
                return consumed
            if msg is None:
                return consumed
            consumed += self.handle(msg)
        return consumed
