"""Per-device configuration for the CAN drivers: MIT motor ranges, motor wiring, the CAN IMU.

Usage::

    from minitaur_hil.can.config import default_motor_configs, ImuConfig
    motors = default_motor_configs()          # the 8 Minitaur motors, emulator order
    motors[0].can_id, motors[0].ranges.p_max  # 8, 12.5

Ranges, sign and temperature scaling are per-motor configuration, not per-model constants: firmware
versions of the same motor model disagree (``docs/reference/mit_motor_can.md`` §6, §8).

Joint side vs motor side: ``motor = direction * joint + offset`` for angles, ``motor = direction * joint``
for velocities and torques. The bus applies this in both directions; the device models and the DBC work on
the motor side.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Emulator (pybullet Minitaur) motor order and sign convention (``docs/reference/minitaur_sim.md`` §3).
MINITAUR_MOTOR_NAMES: tuple[str, ...] = ("FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R")
MINITAUR_MOTOR_DIRECTIONS: tuple[int, ...] = (-1, -1, -1, -1, 1, 1, 1, 1)

#: Default command IDs 0x08..0x0F. The Xsens MTi-600 sends its data on fixed identifiers 0x01..0x07 and
#: 0x11 (Error, Warning, SampleTime, ...); motor IDs 1..8 would share IDs 1 and 5 with the IMU on one bus,
#: and two transmitters on one identifier break CAN arbitration.
DEFAULT_MOTOR_IDS: tuple[int, ...] = tuple(range(0x08, 0x10))


class MitRanges(BaseModel):
    """Fixed-point ranges of one MIT-mode motor (rad, rad/s, N·m, N·m/rad, N·m·s/rad).

    Every bound is a finite number (NaN or inf would turn every conversion into NaN); the outer limits are far
    beyond any MIT firmware's and only catch typos."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    p_min: float = Field(default=-12.5, ge=-1000.0, le=1000.0)
    p_max: float = Field(default=12.5, ge=-1000.0, le=1000.0)
    v_min: float = Field(default=-50.0, ge=-10_000.0, le=10_000.0)
    v_max: float = Field(default=50.0, ge=-10_000.0, le=10_000.0)
    t_min: float = Field(default=-18.0, ge=-10_000.0, le=10_000.0)
    t_max: float = Field(default=18.0, ge=-10_000.0, le=10_000.0)
    kp_min: float = Field(default=0.0, ge=0.0, le=10_000.0)
    kp_max: float = Field(default=500.0, ge=0.0, le=10_000.0)
    kd_min: float = Field(default=0.0, ge=0.0, le=1000.0)
    kd_max: float = Field(default=5.0, ge=0.0, le=1000.0)

    @model_validator(mode="after")
    def _ordered(self) -> MitRanges:
        for name in ("p", "v", "t", "kp", "kd"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not lo < hi:
                raise ValueError(f"{name}_min ({lo}) must be below {name}_max ({hi})")
        return self

    @property
    def p_span(self) -> float:
        return self.p_max - self.p_min


class MotorConfig(BaseModel):
    """Wiring and conversions of one MIT-mode motor on a CAN bus."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    #: Standard 11-bit ID the motor listens on (firmware ``CAN_ID``, 0..127).
    can_id: int = Field(ge=0, le=0x7F)
    #: Standard ID the motor replies on (firmware ``CAN_MASTER``); the motor's own ID is in ``data[0]``.
    reply_id: int = Field(default=0, ge=0, le=0x7FF)
    ranges: MitRanges = MitRanges()
    direction: Literal[-1, 1] = 1
    #: Motor-side angle (rad) at joint angle 0: ``motor = direction * joint + offset``.
    offset: float = 0.0
    #: 6 (mbed firmware, AK V1.x) or 8 (AK V2.x: + temperature and error bytes).
    reply_len: Literal[6, 8] = 8
    #: Temperature °C = raw byte * temperature_scale + temperature_offset. Undocumented by the vendor
    #: (``docs/reference/mit_motor_can.md`` §8); the default reads the raw byte as °C, like TMCC. The scale is positive (a
    #: hotter motor must read hotter: 0 or NaN would blind the over-temperature watchdog).
    temperature_scale: float = Field(default=1.0, gt=0.0, le=10.0)
    temperature_offset: float = Field(default=0.0, ge=-100.0, le=100.0)

    @model_validator(mode="after")
    def _reply_id_differs(self) -> MotorConfig:
        if self.reply_id == self.can_id:
            raise ValueError(f"motor {self.name}: reply_id must differ from can_id ({self.can_id})")
        return self

    @model_validator(mode="after")
    def _offset_in_position_range(self) -> MotorConfig:
        if not self.ranges.p_min <= self.offset <= self.ranges.p_max:
            raise ValueError(
                f"motor {self.name}: offset {self.offset} rad lies outside the position range "
                f"[{self.ranges.p_min}, {self.ranges.p_max}] rad"
            )
        return self

    @property
    def reports_temperature(self) -> bool:
        """Whether the replies carry a temperature byte (6-byte mbed-firmware replies do not)."""
        return self.reply_len == 8

    @property
    def temperature_full_scale_c(self) -> float:
        """The hottest temperature the reply byte can express (raw 255), °C."""
        return self.temperature_c(255)

    def temperature_c(self, raw: int) -> float:
        return raw * self.temperature_scale + self.temperature_offset


class ImuConfig(BaseModel):
    """Identifiers, byte order and staleness of the Xsens MTi-600-style CAN IMU (``docs/reference/can_imu.md``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = "imu"
    euler_id: int = Field(default=0x022, ge=0, le=0x7FF)
    rate_id: int = Field(default=0x032, ge=0, le=0x7FF)
    sample_time_id: int = Field(default=0x005, ge=0, le=0x7FF)
    status_id: int = Field(default=0x011, ge=0, le=0x7FF)
    error_id: int = Field(default=0x001, ge=0, le=0x7FF)
    #: Byte order is an assumption until checked on the device by tilting it (``docs/reference/can_imu.md`` §3).
    byte_order: Literal["big", "little"] = "big"
    #: A sample older than this (s, receive time) is reported with ``fresh = False``.
    stale_after_s: float = Field(default=0.05, gt=0, le=5.0)

    def ids(self) -> frozenset[int]:
        return frozenset({self.euler_id, self.rate_id, self.sample_time_id, self.status_id, self.error_id})


def default_motor_configs(ranges: MitRanges | None = None, reply_len: Literal[6, 8] = 8) -> list[MotorConfig]:
    """The 8 Minitaur motors in the emulator's order, IDs 0x08..0x0F, all replying on ID 0."""
    rng = ranges or MitRanges()
    return [
        MotorConfig(name=name, can_id=can_id, ranges=rng, direction=direction, reply_len=reply_len)  # type: ignore[arg-type]
        for name, can_id, direction in zip(
            MINITAUR_MOTOR_NAMES, DEFAULT_MOTOR_IDS, MINITAUR_MOTOR_DIRECTIONS, strict=True
        )
    ]


def check_unique_ids(
    motors: list[MotorConfig] | tuple[MotorConfig, ...], imu: ImuConfig | None = None
) -> None:
    """Raise ValueError if two devices on one bus would transmit or listen on the same identifier."""
    seen: dict[int, str] = {}
    for m in motors:
        if m.can_id in seen:
            raise ValueError(f"motors {seen[m.can_id]} and {m.name} share CAN ID {m.can_id:#x}")
        seen[m.can_id] = m.name
    names = [m.name for m in motors]
    if len(set(names)) != len(names):
        raise ValueError(f"motor names must be unique: {names}")
    if imu is not None:
        reply_ids = {m.reply_id for m in motors}
        for ident in imu.ids():
            if ident in seen or ident in reply_ids:
                raise ValueError(f"IMU identifier {ident:#x} collides with a motor command or reply ID")
