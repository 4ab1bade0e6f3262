"""MIT-mode ("Mini Cheetah") motor protocol codec, bit-exact with the Ben Katz firmware.

Pure functions and one small per-range codec class; no I/O. Used by ``MotorBus`` (host side) and by the
emulated motor controller in ``devices`` (firmware side).

Usage::

    codec = MitCodec(MitRanges())
    data = codec.pack_command(p=0.1, v=0.0, kp=5.0, kd=0.1, t=0.0)     # 8 bytes, clamped, truncated
    p, v, kp, kd, t = codec.unpack_command(data)                         # firmware decode (float32)
    reply = codec.unpack_reply(codec.pack_reply(8, p=0.1, v=0.0, t=0.0, temperature_raw=30, error=0))

Conversions follow the firmware (``math_ops.c``): ``(int)((x - min) * (2^n - 1) / span)`` in float32 with
truncation and no clamp, so out-of-range values wrap (only the low n bits are sent). ``pack_command``
clamps in SI units first and keeps the raw position at or below 0xFFFE, so a command never equals one of
the three special frames ``FF..FC/FD/FE``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import Enum

from minitaur_hil.can.config import MitRanges

ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12
P_MAX_RAW = 0xFFFE  # raw p below all-ones: no command can look like a special frame
_SAFE_LO, _SAFE_HI = 0.05, 0.95  # fractional parts where double and float32 truncation surely agree


class Special(Enum):
    """The three special frames (host → motor, to the motor's command ID)."""

    ENTER = 0xFC
    EXIT = 0xFD
    ZERO = 0xFE


_SPECIALS = {ENTER_MOTOR_MODE: Special.ENTER, EXIT_MOTOR_MODE: Special.EXIT, SET_ZERO: Special.ZERO}


def special_kind(data: bytes | bytearray) -> Special | None:
    """Which special frame ``data`` is, or None for an ordinary command."""
    return _SPECIALS.get(bytes(data))


_F1 = struct.Struct("<f")
_F5 = struct.Struct("<5f")
_F3 = struct.Struct("<3f")
_REPLY6 = struct.Struct(">BHBBB")
REPLY_HEAD = _REPLY6  #: motor ID, p16, then v/t nibbles (bytes 3..5) of a reply, big-endian
_CMD = struct.Struct(">Q")


def f32(x: float) -> float:
    """Round a Python float to the nearest float32 (what a C ``float`` holds)."""
    return float(_F1.unpack(_F1.pack(x))[0])


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """Firmware ``float_to_uint``: float32 arithmetic, truncation toward zero, low ``bits`` kept (wrap)."""
    span = f32(f32(x_max) - f32(x_min))
    scaled = f32(f32(f32(x) - f32(x_min)) * float((1 << bits) - 1))
    return int(f32(scaled / span)) & ((1 << bits) - 1)


def uint_to_float(x_int: int, x_min: float, x_max: float, bits: int) -> float:
    """Firmware ``uint_to_float``: ``x * span / (2^n - 1) + min`` in float32."""
    span = f32(f32(x_max) - f32(x_min))
    return f32(f32(f32(float(x_int) * span) / float((1 << bits) - 1)) + f32(x_min))


@dataclass(frozen=True, slots=True)
class RawReply:
    """A decoded reply frame, motor side, before unwrapping and direction/offset."""

    motor_id: int
    p_raw: int
    v_raw: int
    t_raw: int
    temperature_raw: int | None
    error: int | None


class MitCodec:
    """Encode and decode MIT frames for one set of ranges (create once per motor, reuse every cycle)."""

    __slots__ = ("_fmax", "_fmin", "_fspan", "_k", "_scale_p", "_scale_t", "_scale_v", "ranges")

    def __init__(self, ranges: MitRanges) -> None:
        self.ranges = ranges
        r = ranges
        mins = (r.p_min, r.v_min, r.kp_min, r.kd_min, r.t_min)
        maxs = (r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max)
        self._fmin = tuple(f32(m) for m in mins)
        self._fmax = maxs
        self._fspan = tuple(f32(f32(hi) - f32(lo)) for lo, hi in zip(mins, maxs, strict=True))
        self._k = tuple(
            float((1 << bits) - 1) / (hi - lo)
            for bits, lo, hi in zip((P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS), mins, maxs, strict=True)
        )
        # Host-side decode in double precision: one multiply-add per field.
        self._scale_p = (r.p_max - r.p_min) / 0xFFFF
        self._scale_v = (r.v_max - r.v_min) / 0xFFF
        self._scale_t = (r.t_max - r.t_min) / 0xFFF

    # -- host → motor --------------------------------------------------------------------------------------

    def command_raw(
        self, p: float, v: float, kp: float, kd: float, t: float
    ) -> tuple[int, int, int, int, int]:
        """Clamp in SI units, then convert like the firmware (float32, truncation). Inputs must be finite."""
        r = self.ranges
        p = r.p_min if p < r.p_min else min(p, r.p_max)
        v = r.v_min if v < r.v_min else min(v, r.v_max)
        kp = r.kp_min if kp < r.kp_min else min(kp, r.kp_max)
        kd = r.kd_min if kd < r.kd_min else min(kd, r.kd_max)
        t = r.t_min if t < r.t_min else min(t, r.t_max)
        # Fast path in double precision. float32 rounding moves a result by < 0.03 LSB (four roundings of
        # 2^-24 relative on at most 65535 LSB), so truncation agrees unless the value sits that close to an
        # integer; only then is the exact float32 sequence replayed.
        k = self._k
        dp, dv = (p - r.p_min) * k[0], (v - r.v_min) * k[1]
        dkp, dkd, dt = (kp - r.kp_min) * k[2], (kd - r.kd_min) * k[3], (t - r.t_min) * k[4]
        ip, iv, ikp, ikd, it = int(dp), int(dv), int(dkp), int(dkd), int(dt)
        # (a field at exactly its minimum is 0 on both paths: zero gains stay on the fast path)
        if not (
            (_SAFE_LO < dp - ip < _SAFE_HI or dp == 0.0)
            and (_SAFE_LO < dv - iv < _SAFE_HI or dv == 0.0)
            and (_SAFE_LO < dkp - ikp < _SAFE_HI or dkp == 0.0)
            and (_SAFE_LO < dkd - ikd < _SAFE_HI or dkd == 0.0)
            and (_SAFE_LO < dt - it < _SAFE_HI or dt == 0.0)
        ):
            ip, iv, ikp, ikd, it = self._command_raw_f32(p, v, kp, kd, t)
        ip &= 0xFFFF
        return (min(ip, P_MAX_RAW), iv & 0xFFF, ikp & 0xFFF, ikd & 0xFFF, it & 0xFFF)

    def _command_raw_f32(
        self, p: float, v: float, kp: float, kd: float, t: float
    ) -> tuple[int, int, int, int, int]:
        """The firmware's float32 sequence, one rounding per C operation, five fields side by side."""
        x32 = _F5.unpack(_F5.pack(p, v, kp, kd, t))
        mins, spans = self._fmin, self._fspan
        d = _F5.unpack(_F5.pack(*(x - m for x, m in zip(x32, mins, strict=True))))
        s = _F5.unpack(_F5.pack(d[0] * 65535.0, d[1] * 4095.0, d[2] * 4095.0, d[3] * 4095.0, d[4] * 4095.0))
        q = _F5.unpack(_F5.pack(*(a / b for a, b in zip(s, spans, strict=True))))
        return (int(q[0]), int(q[1]), int(q[2]), int(q[3]), int(q[4]))

    def pack_command(self, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
        """The 8-byte command frame for motor-side set-points (clamped; never a special frame)."""
        return pack_command_raw(*self.command_raw(p, v, kp, kd, t))

    # -- firmware side --------------------------------------------------------------------------------------

    def unpack_command(self, data: bytes | bytearray) -> tuple[float, float, float, float, float]:
        """Firmware ``unpack_cmd``: raw fields → (p, v, kp, kd, t) in float32 arithmetic."""
        b = data
        sp = self._fspan
        m = self._fmin
        prod = _F5.unpack(
            _F5.pack(
                float(b[0] << 8 | b[1]) * sp[0],
                float(b[2] << 4 | b[3] >> 4) * sp[1],
                float((b[3] & 0xF) << 8 | b[4]) * sp[2],
                float(b[5] << 4 | b[6] >> 4) * sp[3],
                float((b[6] & 0xF) << 8 | b[7]) * sp[4],
            )
        )
        div = _F5.unpack(
            _F5.pack(
                prod[0] / 65535.0, prod[1] / 4095.0, prod[2] / 4095.0, prod[3] / 4095.0, prod[4] / 4095.0
            )
        )
        out = _F5.unpack(_F5.pack(div[0] + m[0], div[1] + m[1], div[2] + m[2], div[3] + m[3], div[4] + m[4]))
        return (out[0], out[1], out[2], out[3], out[4])

    def pack_reply(
        self,
        motor_id: int,
        p: float,
        v: float,
        t: float,
        temperature_raw: int | None = None,
        error: int | None = None,
    ) -> bytes:
        """Firmware ``pack_reply``: truncation, no clamp (values wrap). 8 bytes when temperature is given."""
        # float_to_uint for the three fields side by side (same float32 steps, no clamp: values wrap).
        mins, spans = self._fmin, self._fspan
        x = _F3.unpack(_F3.pack(p, v, t))
        d = _F3.unpack(_F3.pack(x[0] - mins[0], x[1] - mins[1], x[2] - mins[4]))
        s = _F3.unpack(_F3.pack(d[0] * 65535.0, d[1] * 4095.0, d[2] * 4095.0))
        q = _F3.unpack(_F3.pack(s[0] / spans[0], s[1] / spans[1], s[2] / spans[4]))
        p_int, v_int, t_int = int(q[0]) & 0xFFFF, int(q[1]) & 0xFFF, int(q[2]) & 0xFFF
        head = _REPLY6.pack(
            motor_id & 0xFF, p_int, v_int >> 4, ((v_int & 0xF) << 4) | (t_int >> 8), t_int & 0xFF
        )
        if temperature_raw is None:
            return head
        return head + bytes((temperature_raw & 0xFF, (error or 0) & 0xFF))

    # -- motor → host ---------------------------------------------------------------------------------------

    @staticmethod
    def unpack_reply(data: bytes | bytearray) -> RawReply:
        """Split a 6-, 7- or 8-byte reply into raw fields (7 bytes: STM32 voltage byte, ignored)."""
        motor_id, p_raw, b3, b4, b5 = _REPLY6.unpack_from(data)
        temp = data[6] if len(data) == 8 else None
        err = data[7] if len(data) == 8 else None
        return RawReply(motor_id, p_raw, (b3 << 4) | (b4 >> 4), ((b4 & 0xF) << 8) | b5, temp, err)

    def position(self, p_raw: int) -> float:
        """Position (rad, motor side) of a raw count; counts past 0xFFFF (unwrapped) extend linearly."""
        return p_raw * self._scale_p + self.ranges.p_min

    def velocity(self, v_raw: int) -> float:
        return v_raw * self._scale_v + self.ranges.v_min

    def torque(self, t_raw: int) -> float:
        return t_raw * self._scale_t + self.ranges.t_min


def pack_command_raw(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """Pack raw fields MSB first: p 16 | v 12 | kp 12 | kd 12 | t 12 (``docs/reference/mit_motor_can.md`` §2)."""
    return _CMD.pack(p << 48 | v << 36 | kp << 24 | kd << 12 | t)


def unpack_command_raw(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """Firmware ``unpack_cmd`` byte arithmetic → raw (p, v, kp, kd, t)."""
    b = data
    return (
        b[0] << 8 | b[1],
        b[2] << 4 | b[3] >> 4,
        (b[3] & 0xF) << 8 | b[4],
        b[5] << 4 | b[6] >> 4,
        (b[6] & 0xF) << 8 | b[7],
    )
