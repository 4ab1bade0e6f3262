"""MIT codec against vectors worked out by hand from the bit layout (docs/reference/mit_motor_can.md §2, §4, §5).

Each expected byte string below was computed on paper: raw = trunc((x - min) * (2^n - 1) / span), then
packed p16 | v12 | kp12 | kd12 | t12 MSB first. Ranges: ±12.5 rad, ±50 rad/s, 0..500, 0..5, ±18 N·m.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from minitaur_hil.can.config import MitRanges
from minitaur_hil.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    MitCodec,
    Special,
    float_to_uint,
    pack_command_raw,
    special_kind,
    uint_to_float,
    unpack_command_raw,
)

CODEC = MitCodec(MitRanges())


@pytest.mark.parametrize(
    ("p", "v", "kp", "kd", "t", "expected"),
    [
        # physical zeros: 12.5*65535/25 = 32767.5 -> 0x7FFF; 50*4095/100 = 2047.5 -> 0x7FF; t likewise
        (0.0, 0.0, 0.0, 0.0, 0.0, "7FFF7FF0000007FF"),
        # p 13.5*65535/25 = 35388.9 -> 0x8A3C; v 51*40.95 = 2088.45 -> 0x828; kp 81.9 -> 0x051;
        # kd 409.5 -> 0x199; t 19*4095/36 = 2161.25 -> 0x871
        (1.0, 1.0, 10.0, 0.5, 1.0, "8A3C828051199871"),
        # all minimums: every raw field 0
        (-12.5, -50.0, 0.0, 0.0, -18.0, "0000000000000000"),
        # all maximums: raw p capped at 0xFFFE so the frame can never be FF..FC/FD/FE
        (12.5, 50.0, 500.0, 5.0, 18.0, "FFFEFFFFFFFFFFFF"),
        # out of range is clamped in SI units before conversion (no wrap on the command path)
        (40.0, -80.0, 900.0, -1.0, 30.0, "FFFE000FFF000FFF"),
    ],
)
def test_command_vectors(p: float, v: float, kp: float, kd: float, t: float, expected: str) -> None:
    assert CODEC.pack_command(p, v, kp, kd, t).hex().upper() == expected


def test_truncation_not_rounding() -> None:
    # 32767.5 rounds (half-to-even) to 32768 but the firmware truncates to 32767: 0.0 is not representable.
    assert float_to_uint(0.0, -12.5, 12.5, 16) == 0x7FFF
    assert float_to_uint(0.0, -50.0, 50.0, 12) == 0x7FF
    assert uint_to_float(0x7FFF, -12.5, 12.5, 16) == pytest.approx(-12.5 + 32767 * 25 / 65535, abs=1e-6)


def test_firmware_conversion_wraps_out_of_range() -> None:
    # 25.5 * 65535 / 25 = 66845.7 -> 66845 & 0xFFFF = 1309; -0.5 * 2621.4 = -1310.7 -> -1310 & 0xFFFF
    assert float_to_uint(13.0, -12.5, 12.5, 16) == 1309
    assert float_to_uint(-13.0, -12.5, 12.5, 16) == 0x10000 - 1310
    # less than one LSB below the minimum truncates toward zero, so it does not wrap
    assert float_to_uint(-12.5001, -12.5, 12.5, 16) == 0


def test_reply_vector_8_and_6_bytes() -> None:
    # motor 8, p = v = t = 0 -> 7FFF, 7FF, 7FF; byte 4 = v[3..0] << 4 | t[11..8] = 0xF7; temp 30, error 2
    assert CODEC.pack_reply(8, 0.0, 0.0, 0.0, 30, 2).hex().upper() == "087FFF7FF7FF1E02"
    assert CODEC.pack_reply(8, 0.0, 0.0, 0.0).hex().upper() == "087FFF7FF7FF"
    r = CODEC.unpack_reply(bytes.fromhex("087FFF7FF7FF1E02"))
    assert (r.motor_id, r.p_raw, r.v_raw, r.t_raw, r.temperature_raw, r.error) == (
        8,
        0x7FFF,
        0x7FF,
        0x7FF,
        30,
        2,
    )
    r6 = CODEC.unpack_reply(bytes.fromhex("0A0000FFF000"))
    assert (r6.motor_id, r6.p_raw, r6.v_raw, r6.t_raw, r6.temperature_raw) == (10, 0, 0xFFF, 0, None)


def test_firmware_unpack_of_hand_packed_command() -> None:
    raw = unpack_command_raw(bytes.fromhex("8A3C828051199871"))
    assert raw == (0x8A3C, 0x828, 0x051, 0x199, 0x871)
    p, v, kp, kd, t = CODEC.unpack_command(bytes.fromhex("8A3C828051199871"))
    assert p == pytest.approx(0x8A3C * 25 / 65535 - 12.5, abs=1e-5)
    assert v == pytest.approx(0x828 * 100 / 4095 - 50, abs=1e-4)
    assert kp == pytest.approx(0x051 * 500 / 4095, abs=1e-4)
    assert kd == pytest.approx(0x199 * 5 / 4095, abs=1e-6)
    assert t == pytest.approx(0x871 * 36 / 4095 - 18, abs=1e-4)


def test_raw_packing_layout() -> None:
    # one distinct nibble pattern per field shows where each bit lands
    assert pack_command_raw(0x1234, 0x567, 0x89A, 0xBCD, 0xEF0).hex().upper() == "123456789ABCDEF0"


def test_special_frames() -> None:
    assert ENTER_MOTOR_MODE.hex().upper() == "FFFFFFFFFFFFFFFC"
    assert special_kind(ENTER_MOTOR_MODE) is Special.ENTER
    assert special_kind(EXIT_MOTOR_MODE) is Special.EXIT
    assert special_kind(SET_ZERO) is Special.ZERO
    assert special_kind(bytes.fromhex("7FFF7FF0000007FF")) is None
    # FF..FC is also a valid command pattern: p, v, kp, kd at full scale, t raw 0xFFC
    assert unpack_command_raw(ENTER_MOTOR_MODE) == (0xFFFF, 0xFFF, 0xFFF, 0xFFF, 0xFFC)


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@settings(max_examples=300, deadline=None)
@given(finite, finite, finite, finite, finite)
def test_no_command_is_a_special_frame(p: float, v: float, kp: float, kd: float, t: float) -> None:
    data = CODEC.pack_command(p, v, kp, kd, t)
    assert special_kind(data) is None
    assert unpack_command_raw(data)[0] <= 0xFFFE


@settings(max_examples=300, deadline=None)
@given(st.floats(-12.5, 12.5), st.floats(-50, 50), st.floats(0, 500), st.floats(0, 5), st.floats(-18, 18))
def test_round_trip_within_one_lsb_below(p: float, v: float, kp: float, kd: float, t: float) -> None:
    # truncation: the decoded value is at most one LSB below the input (plus float32 noise), never above
    back = CODEC.unpack_command(CODEC.pack_command(p, v, kp, kd, t))
    lsbs = (25 / 65535, 100 / 4095, 500 / 4095, 5 / 4095, 36 / 4095)
    for x, y, lsb in zip((p, v, kp, kd, t), back, lsbs, strict=True):
        assert x - lsb - 1e-5 <= y <= x + 1e-5 + (lsb if x >= 12.5 - lsb else 0)


def test_host_decode_matches_firmware_decode() -> None:
    for raw in (0, 1, 0x7FFF, 0xFFFE, 0xFFFF):
        assert CODEC.position(raw) == pytest.approx(uint_to_float(raw, -12.5, 12.5, 16), abs=1e-5)
    assert CODEC.position(0x10000) == pytest.approx(12.5 + 25 / 65535)  # unwrapped counts extend linearly
    assert math.isclose(CODEC.torque(0xFFF), 18.0) and math.isclose(CODEC.velocity(0), -50.0)


@settings(max_examples=500, deadline=None)
@given(st.floats(-40, 40), st.floats(-120, 120), st.floats(-50, 50))
def test_batched_reply_packing_equals_scalar_firmware_conversion(p: float, v: float, t: float) -> None:
    r = CODEC.unpack_reply(CODEC.pack_reply(9, p, v, t, 0, 0))
    assert r.p_raw == float_to_uint(p, -12.5, 12.5, 16)
    assert r.v_raw == float_to_uint(v, -50.0, 50.0, 12)
    assert r.t_raw == float_to_uint(t, -18.0, 18.0, 12)


@settings(max_examples=500, deadline=None)
@given(st.floats(-12.5, 12.5), st.floats(-50, 50), st.floats(0, 500), st.floats(0, 5), st.floats(-18, 18))
def test_batched_command_packing_equals_scalar_firmware_conversion(
    p: float, v: float, kp: float, kd: float, t: float
) -> None:
    raw = unpack_command_raw(CODEC.pack_command(p, v, kp, kd, t))
    expected = (
        min(float_to_uint(p, -12.5, 12.5, 16), 0xFFFE),
        float_to_uint(v, -50.0, 50.0, 12),
        float_to_uint(kp, 0.0, 500.0, 12),
        float_to_uint(kd, 0.0, 5.0, 12),
        float_to_uint(t, -18.0, 18.0, 12),
    )
    assert raw == expected


def test_fast_path_agrees_with_float32_at_every_lsb_boundary() -> None:
    # values a hair either side of each raw step, where double and float32 truncation could disagree
    ranges = MitRanges(p_min=-12.5, p_max=12.5, v_min=-22.5, v_max=22.5, t_min=-25.64, t_max=25.64)
    codec = MitCodec(ranges)
    for k in range(0, 65535, 97):
        for eps in (-1e-9, 0.0, 1e-9, 1e-6):
            p = -12.5 + k * 25.0 / 65535 + eps
            v = -22.5 + (k % 4095) * 45.0 / 4095 + eps
            t = -25.64 + (k % 4095) * 51.28 / 4095 + eps
            raw = unpack_command_raw(codec.pack_command(p, v, 0.0, 0.0, t))
            assert raw[0] == min(float_to_uint(min(max(p, -12.5), 12.5), -12.5, 12.5, 16), 0xFFFE)
            assert raw[1] == float_to_uint(min(max(v, -22.5), 22.5), -22.5, 22.5, 12)
            assert raw[4] == float_to_uint(min(max(t, -25.64), 25.64), -25.64, 25.64, 12)
