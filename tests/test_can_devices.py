"""Firmware behaviour of the emulated MIT motor and CAN IMU, frame by frame (no bus needed)."""

from __future__ import annotations

import math
import struct

import can
import pytest

from minitaur_hil.can.config import ImuConfig, MotorConfig
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, FrameEvent
from minitaur_hil.can.mit import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, MitCodec

CFG = MotorConfig(name="m", can_id=8)
CODEC = MitCodec(CFG.ranges)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def motor(firmware: str = "stm32", **kw: float) -> tuple[EmulatedMotor, FakeClock]:
    clock = FakeClock()
    return EmulatedMotor(CFG, firmware=firmware, clock=clock, **kw), clock  # type: ignore[arg-type]


def test_reply_reports_state_before_the_command_applies() -> None:
    m, _ = motor()
    m.set_measured(1.0, 2.0, 3.0, 40.0)
    reply = m.handle(CODEC.pack_command(0.5, 0.0, 10.0, 0.1, 0.0))
    assert reply is not None and len(reply) == 8
    r = CODEC.unpack_reply(reply)
    assert r.motor_id == 8 and r.temperature_raw == 40 and r.error == 0
    assert CODEC.position(r.p_raw) == pytest.approx(1.0, abs=4e-4)
    assert CODEC.velocity(r.v_raw) == pytest.approx(2.0, abs=0.025)
    assert CODEC.torque(r.t_raw) == pytest.approx(3.0, abs=0.009)


def test_stm32_stores_commands_in_rest_and_applies_them_on_enable() -> None:
    m, _ = motor("stm32")
    m.handle(CODEC.pack_command(1.0, 0.0, 50.0, 0.0, 0.0))
    assert not m.command.enabled and m.command.kp == pytest.approx(50.0, abs=0.13)
    assert m.torque(0.0, 0.0) == 0.0  # disabled: no torque
    m.handle(ENTER_MOTOR_MODE)
    # the initial kick: kp * (1.0 - 0) = 50 N·m, limited to the ±18 N·m torque range
    assert m.torque(0.0, 0.0) == pytest.approx(18.0)


def test_mbed_ignores_commands_in_rest() -> None:
    m, _ = motor("mbed")
    assert m.handle(CODEC.pack_command(1.0, 0.0, 50.0, 0.0, 0.0)) is not None  # still replies
    m.handle(ENTER_MOTOR_MODE)
    assert m.command.kp == 0.0 and m.torque(0.0, 0.0) == 0.0


def test_pd_law_and_feedforward_filter() -> None:
    m, _ = motor()
    m.handle(ENTER_MOTOR_MODE)
    m.handle(CODEC.pack_command(0.5, 1.0, 10.0, 0.2, 2.0))
    p, v, kp, kd, t = CODEC.unpack_command(CODEC.pack_command(0.5, 1.0, 10.0, 0.2, 2.0))
    expected = kp * (p - 0.1) + kd * (v - 0.5) + t
    assert m.torque(0.1, 0.5) == pytest.approx(expected)
    m2, _ = motor()
    m2.handle(ENTER_MOTOR_MODE)
    m2.handle(CODEC.pack_command(0.0, 0.0, 0.0, 0.0, 2.0))
    # one 25 µs tick of the 0.9/0.1 low-pass: 10 % of the new feed-forward
    assert m2.torque(0.0, 0.0, dt=25e-6) == pytest.approx(
        0.1 * CODEC.unpack_command(CODEC.pack_command(0.0, 0.0, 0.0, 0.0, 2.0))[4] + 0.0 * 0.9, rel=1e-6
    )


def test_watchdog_goes_limp_but_stays_enabled() -> None:
    m, clock = motor(timeout_s=0.025)
    m.handle(ENTER_MOTOR_MODE)
    m.handle(CODEC.pack_command(0.5, 0.0, 10.0, 0.2, 1.0))
    clock.t = 0.02
    assert m.command.kp == pytest.approx(10.0, abs=0.13)
    clock.t = 0.03
    c = m.command
    assert c.enabled and c.kp == 0.0 and c.kd == 0.0 and c.tau_ff == 0.0
    assert m.counters.watchdog_trips == 1
    m.handle(CODEC.pack_command(0.5, 0.0, 10.0, 0.2, 1.0))
    assert m.command.kp == pytest.approx(10.0, abs=0.13)


def test_exit_zeroes_the_stored_command() -> None:
    m, _ = motor()
    m.handle(ENTER_MOTOR_MODE)
    m.handle(CODEC.pack_command(0.5, 0.0, 10.0, 0.2, 1.0))
    m.handle(EXIT_MOTOR_MODE)
    assert not m.enabled and m.command.kp == 0.0 and m.command.tau_ff == 0.0


def test_stm32_zero_only_in_rest_with_silence() -> None:
    m, clock = motor("stm32", zero_silence_s=1.0)
    m.set_measured(0.7, 0.0, 0.0)
    m.handle(ENTER_MOTOR_MODE)
    assert m.handle(SET_ZERO) is not None and m.zero_offset == 0.0  # ignored in motor mode
    m.handle(EXIT_MOTOR_MODE)
    assert m.handle(SET_ZERO) is None
    clock.t = 0.5
    assert m.handle(CODEC.pack_command(0, 0, 0, 0, 0)) is None  # flash write: silent
    clock.t = 1.01
    reply = m.handle(CODEC.pack_command(0, 0, 0, 0, 0))
    assert reply is not None and abs(CODEC.position(CODEC.unpack_reply(reply).p_raw)) < 4e-4
    assert m.zero_offset == 0.7
    assert m.command.q_des == pytest.approx(0.7, abs=1e-3)  # physics frame: p_des 0 is the new zero


def test_mbed_zero_immediate_in_any_state() -> None:
    m, _ = motor("mbed")
    m.set_measured(-0.4, 0.0, 0.0)
    m.handle(ENTER_MOTOR_MODE)
    reply = m.handle(SET_ZERO)
    assert reply is not None and abs(CODEC.position(CODEC.unpack_reply(reply).p_raw)) < 4e-4


def test_wrong_dlc_is_counted_not_answered() -> None:
    m, _ = motor()
    assert m.handle(b"\x01\x02\x03") is None and m.counters.bad_dlc == 1


def test_six_byte_profile_and_temperature_scaling() -> None:
    m6 = EmulatedMotor(MotorConfig(name="a", can_id=9, reply_len=6))
    assert len(m6.handle(CODEC.pack_command(0, 0, 0, 0, 0)) or b"") == 6
    mt = EmulatedMotor(MotorConfig(name="b", can_id=10, temperature_offset=-40.0))
    mt.set_measured(0, 0, 0, temperature=35.0)
    reply = mt.handle(CODEC.pack_command(0, 0, 0, 0, 0))
    assert reply is not None and reply[6] == 75  # raw = (35 - (-40)) / 1


def test_imu_frames_quantised_and_saturated() -> None:
    imu = EmulatedImu()
    imu.set_measured(math.radians(10.0), math.radians(-200.0), 1.0, 100.0, 1.2345)
    st, eu, rt, status = imu.frames()
    assert (st.arbitration_id, eu.arbitration_id, rt.arbitration_id, status.arbitration_id) == (
        5,
        0x22,
        0x32,
        0x11,
    )
    assert struct.unpack(">I", st.data)[0] == 12345
    roll, pitch, _ = struct.unpack(">hhh", eu.data)
    assert roll == 1280 and pitch == -25600  # 10° * 128; -200° * 128 = -25600 (inside int16)
    gx, gy, _ = struct.unpack(">hhh", rt.data)
    assert gx == 512 and gy == 32767  # 100 rad/s saturates at int16
    assert struct.unpack(">I", status.data)[0] == 3
    little = EmulatedImu(ImuConfig(byte_order="little"))
    little.set_measured(math.radians(10.0), 0, 0, 0, 0)
    assert struct.unpack("<hhh", little.frames()[1].data)[0] == 1280


def test_host_full_set_event_and_callback_errors_do_not_kill_it() -> None:
    a = can.Bus(interface="virtual", channel="devices-test-full-set", ignore_config=True)
    b = can.Bus(interface="virtual", channel="devices-test-full-set", ignore_config=True)
    try:
        motors = [EmulatedMotor(MotorConfig(name=f"m{i}", can_id=8 + i)) for i in range(2)]
        host = DeviceHost(b, motors)
        events: list[FrameEvent] = []
        host.on_after_frame(events.append)
        host.on_after_frame(lambda ev: 1 / 0)  # type: ignore[func-returns-value]
        for i in (0, 0, 1):
            a.send(
                can.Message(
                    arbitration_id=8 + i, data=CODEC.pack_command(0, 0, 0, 0, 0), is_extended_id=False
                )
            )
        a.send(can.Message(arbitration_id=0x300, data=b"", is_extended_id=False))
        assert host.poll(0.5) == 4
        assert [e.full_set for e in events] == [False, False, True, False]
        assert [e.replied for e in events] == [True, True, True, False]
        assert host.counters.callback_errors == 4 and host.counters.unknown_id == 1
        replies = [a.recv(0.5) for _ in range(3)]
        assert [r.data[0] for r in replies if r is not None] == [8, 8, 9]
    finally:
        a.shutdown()
        b.shutdown()


def test_wire_model_serialises_replies_at_the_bit_rate() -> None:
    a = can.Bus(interface="virtual", channel="devices-test-wire", ignore_config=True)
    b = can.Bus(interface="virtual", channel="devices-test-wire", ignore_config=True)
    try:
        motors = [EmulatedMotor(MotorConfig(name=f"m{i}", can_id=8 + i)) for i in range(8)]
        # 10 kbit/s: each 8-byte frame takes 13.5 ms, so 8 commands + 8 replies need >= 216 ms of wire
        host = DeviceHost(b, motors, bitrate=10_000).start()
        import time

        t0 = time.monotonic()
        for i in range(8):
            a.send(
                can.Message(
                    arbitration_id=8 + i, data=CODEC.pack_command(0, 0, 0, 0, 0), is_extended_id=False
                )
            )
        got = [a.recv(2.0) for _ in range(8)]
        elapsed = time.monotonic() - t0
        host.close()
        assert all(g is not None for g in got)
        assert elapsed >= 16 * 135 / 10_000 * 0.99
    finally:
        a.shutdown()
        b.shutdown()
