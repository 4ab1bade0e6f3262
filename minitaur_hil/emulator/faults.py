"""Fault injection for the emulated robot: one named-knob surface over the device models and the mocap server.

==================  ======================  =============================================================
knob                value                   effect on the wire
==================  ======================  =============================================================
``drop_replies``    int N                   the next N replies of the motor(s) are not sent
``drop_rate``       float 0..1              each reply is lost with this probability
``reply_latency_s`` float s                 replies leave this much later (other frames are not held up)
``corrupt``         motor_id|dlc|random|""  replies with a wrong ID byte, truncated to 4 bytes, or noise
``fault_code``      int 0..6                error byte of 8-byte replies (1 over-temperature, …)
``silent``          bool                    the motor still obeys commands but never answers
``imu_dropout``     bool                    the IMU sends nothing
``imu_drop_next``   int N                   the next N IMU samples are not sent
``mocap_loss``      bool                    no NatNet frames at all
``mocap_drop_rate`` float 0..1              each NatNet frame lost with this probability
``mocap_occluded``  bool                    the body is reported untracked (last pose repeated, as Motive)
``mocap_nan``       bool                    the body's position is sent as NaN
==================  ======================  =============================================================

Motor knobs take ``motor`` = an index 0..7, a motor name ("FL-L"), or None for all eight.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from minitaur_hil.can.devices import EmulatedImu, EmulatedMotor
from minitaur_hil.mocap.natnet_server import NatNetServer

MOTOR_KNOBS = ("drop_replies", "drop_rate", "reply_latency_s", "corrupt", "fault_code", "silent")
IMU_KNOBS = ("imu_dropout", "imu_drop_next")
MOCAP_KNOBS = ("mocap_loss", "mocap_drop_rate", "mocap_occluded", "mocap_nan")
KNOBS = MOTOR_KNOBS + IMU_KNOBS + MOCAP_KNOBS
_CORRUPT = ("motor_id", "dlc", "random")


class FaultError(ValueError):
    """An unknown knob, motor or value; the message lists what is allowed."""


class EmulatorFaults:
    """Set and clear faults; every change takes effect on the next frame."""

    def __init__(
        self, motors: Sequence[EmulatedMotor], imu: EmulatedImu, natnet: NatNetServer | None, body_id: int
    ) -> None:
        self._motors = list(motors)
        self._imu = imu
        self._natnet = natnet
        self._body_id = body_id
        #: Read by the emulator before each NatNet frame.
        self.mocap_loss = False

    def motor_indices(self, motor: int | str | None) -> list[int]:
        if motor is None:
            return list(range(len(self._motors)))
        if isinstance(motor, str) and not motor.isdigit():
            names = [m.config.name for m in self._motors]
            if motor not in names:
                raise FaultError(f"unknown motor {motor!r}; motors: {', '.join(names)}")
            return [names.index(motor)]
        index = int(motor)
        if not 0 <= index < len(self._motors):
            raise FaultError(f"motor index {index} out of range 0..{len(self._motors) - 1}")
        return [index]

    def set(self, knob: str, value: Any, motor: int | str | None = None) -> None:
        """Set one knob (see the module table)."""
        if knob in MOTOR_KNOBS:
            for i in self.motor_indices(motor):
                self._set_motor(self._motors[i], knob, value)
        elif knob == "imu_dropout":
            self._imu.silent = bool(value)
        elif knob == "imu_drop_next":
            self._imu.drop_next = _nonneg_int(knob, value)
        elif knob in MOCAP_KNOBS:
            self._set_mocap(knob, value)
        else:
            raise FaultError(f"unknown fault {knob!r}; knobs: {', '.join(KNOBS)}")

    def _set_motor(self, m: EmulatedMotor, knob: str, value: Any) -> None:
        f = m.faults
        if knob == "drop_replies":
            f.drop_next = _nonneg_int(knob, value)
        elif knob == "drop_rate":
            f.drop_probability = _fraction(knob, value)
        elif knob == "reply_latency_s":
            latency = float(value)
            if not 0.0 <= latency <= 10.0:
                raise FaultError("reply_latency_s must be within 0..10 s")
            f.extra_latency_s = latency
        elif knob == "corrupt":
            if value in (None, "", "none"):
                f.corrupt = None
            elif value in _CORRUPT:
                f.corrupt = value
            else:
                raise FaultError(f"corrupt must be one of {', '.join(_CORRUPT)} or none, got {value!r}")
        elif knob == "fault_code":
            code = _nonneg_int(knob, value)
            if code > 255:
                raise FaultError("fault_code is one byte (0..255; 1..6 are the MIT codes)")
            f.fault_code = code
        else:
            f.silent = bool(value)

    def _set_mocap(self, knob: str, value: Any) -> None:
        if knob == "mocap_loss":
            self.mocap_loss = bool(value)
            return
        if self._natnet is None:
            raise FaultError(f"{knob}: this emulator runs without NatNet")
        nf = self._natnet.faults
        if knob == "mocap_drop_rate":
            nf.drop_rate = _fraction(knob, value)
        elif knob == "mocap_occluded":
            (nf.occluded.add if value else nf.occluded.discard)(self._body_id)
        else:
            (nf.nan_bodies.add if value else nf.nan_bodies.discard)(self._body_id)

    def clear(self) -> None:
        """Remove every fault."""
        for m in self._motors:
            m.faults.drop_next = 0
            m.faults.drop_probability = 0.0
            m.faults.extra_latency_s = 0.0
            m.faults.corrupt = None
            m.faults.fault_code = 0
            m.faults.silent = False
        self._imu.silent = False
        self._imu.drop_next = 0
        self.mocap_loss = False
        if self._natnet is not None:
            nf = self._natnet.faults
            nf.drop_rate = 0.0
            nf.occluded.discard(self._body_id)
            nf.nan_bodies.discard(self._body_id)

    def snapshot(self) -> dict[str, Any]:
        """The current settings (JSON-friendly), for ``status``."""
        out: dict[str, Any] = {
            "motors": {
                m.config.name: {
                    "drop_replies": m.faults.drop_next,
                    "drop_rate": m.faults.drop_probability,
                    "reply_latency_s": m.faults.extra_latency_s,
                    "corrupt": m.faults.corrupt or "",
                    "fault_code": m.faults.fault_code,
                    "silent": m.faults.silent,
                }
                for m in self._motors
            },
            "imu_dropout": self._imu.silent,
            "imu_drop_next": self._imu.drop_next,
            "mocap_loss": self.mocap_loss,
        }
        if self._natnet is not None:
            nf = self._natnet.faults
            out["mocap_drop_rate"] = nf.drop_rate
            out["mocap_occluded"] = self._body_id in nf.occluded
            out["mocap_nan"] = self._body_id in nf.nan_bodies
        return out


def _nonneg_int(knob: str, value: Any) -> int:
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise FaultError(f"{knob} must be an integer ≥ 0, got {value!r}") from None
    if n < 0:
        raise FaultError(f"{knob} must be ≥ 0, got {n}")
    return n


def _fraction(knob: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise FaultError(f"{knob} must be a number in 0..1, got {value!r}") from None
    if not 0.0 <= x <= 1.0:
        raise FaultError(f"{knob} must be within 0..1, got {x}")
    return x
