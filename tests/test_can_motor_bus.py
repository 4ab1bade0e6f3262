"""MotorBus against the emulated motors, re-run over the virtual bus and the socketcand transport."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest

from minitaur_hil.can.imu import Imu
from minitaur_hil.can.mit import MitCodec
from minitaur_hil.can.motor_bus import MotorBus, MotorBusError, MotorCommand
from minitaur_hil.can.spec import SocketcandServer, open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from tests.helpers import wait_until

TIMEOUT = 0.05  # generous: two loaded CPU cores shared by the whole team


@dataclass
class Rig:
    robot: StandRig
    motors: MotorBus


@pytest.fixture(params=["virtual", "socketcand"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    robot = StandRig(RigSettings(step_s=0.002, zero_silence_s=0.02)).start()
    server = SocketcandServer(robot.spec).start() if request.param == "socketcand" else None
    bus = open_bus(server.spec if server else robot.spec)
    motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=TIMEOUT, imu=Imu())
    try:
        yield Rig(robot, motors)
    finally:
        motors.close()
        bus.shutdown()
        if server:
            server.close()
        robot.close()


@pytest.fixture(params=["virtual", "socketcand"])
def bare(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """Devices without dynamics: the test sets what the encoders read."""
    robot = StandRig(RigSettings(physics=False)).start()
    server = SocketcandServer(robot.spec).start() if request.param == "socketcand" else None
    bus = open_bus(server.spec if server else robot.spec)
    motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=TIMEOUT, imu=Imu())
    try:
        yield Rig(robot, motors)
    finally:
        motors.close()
        bus.shutdown()
        if server:
            server.close()
        robot.close()


def hold(q: float, kp: float = 8.0, kd: float = 0.3) -> list[MotorCommand]:
    return [MotorCommand.hold(q, kp, kd)] * 8


def test_enable_hold_disable(rig: Rig) -> None:
    rig.motors.enable()
    assert all(m.enabled for m in rig.robot.motors)
    for _ in range(400):
        states = rig.motors.cycle(hold(0.3))
    assert all(s.fresh for s in states)
    assert [round(s.q, 1) for s in states] == [0.3] * 8
    # joint side: the left motors (direction -1) sit at -0.3 rad on the motor side
    assert rig.robot.positions[0] == pytest.approx(-0.3, abs=0.02)
    assert rig.robot.positions[4] == pytest.approx(0.3, abs=0.02)
    assert all(s.temperature is not None and s.temperature >= 30.0 for s in states)
    assert all(s.fault == 0 for s in states)
    assert rig.motors.stats.missing == 0
    assert rig.motors.disable() == []
    assert not any(m.enabled for m in rig.robot.motors)
    assert all(m.command.kp == 0.0 and m.command.kd == 0.0 for m in rig.robot.motors)


def test_enable_sends_limp_first_so_a_stale_command_cannot_kick(rig: Rig) -> None:
    # Leave a stiff command stored in a disabled motor (the STM32 firmware unpacks commands in rest mode).
    codec = MitCodec(rig.robot.motor_configs[0].ranges)
    rig.motors.bus.send(
        can.Message(
            arbitration_id=rig.robot.motor_configs[0].can_id,
            data=codec.pack_command(5.0, 0.0, 200.0, 1.0, 0.0),
            is_extended_id=False,
        )
    )
    wait_until(
        lambda: rig.robot.motors[0].command.kp != 0.0,
        2.0,
        what="the motor to take the command",
        interval_s=0.001,
    )
    assert rig.robot.motors[0].command.kp == pytest.approx(200.0, abs=0.2)
    rig.motors.enable()
    first = rig.robot.motors[0].command
    assert first.enabled and first.kp == 0.0 and first.kd == 0.0
    assert abs(first.tau_ff) < 36 / 4095  # 0.0 is not representable: the -½ LSB truncation bias
    assert first.q_des == pytest.approx(rig.robot.positions[0], abs=1e-3)  # limp command at the measured pose


def test_enable_refuses_without_fresh_replies_and_rolls_back(rig: Rig) -> None:
    rig.robot.motors[5].faults.silent = True
    with pytest.raises(MotorBusError, match="FR-R"):
        rig.motors.enable()
    assert not rig.motors.enabled
    assert not any(m.enabled for m in rig.robot.motors)


def test_missing_and_late_replies_are_stale_not_errors(rig: Rig) -> None:
    rig.motors.enable()
    rig.motors.cycle(hold(0.0))
    rig.robot.motors[2].faults.drop_next = 1
    states = rig.motors.cycle(hold(0.0))
    assert not states[2].fresh and all(s.fresh for i, s in enumerate(states) if i != 2)
    assert states[2].age_s >= TIMEOUT
    assert rig.motors.stats.missing == 1 and rig.motors.stats.missing_by_motor["BL-L"] == 1
    rig.robot.motors[3].faults.extra_latency_s = 3 * TIMEOUT
    states = rig.motors.cycle(hold(0.0))
    assert not states[3].fresh
    rig.robot.motors[3].faults.extra_latency_s = 0.0
    # Time, not a condition: a reply counts as late only when it lands between cycles (one landing during a
    # cycle is taken for that cycle's reply), and nothing here can see it land without racing the bus.
    time.sleep(4 * TIMEOUT)
    states = rig.motors.cycle(hold(0.0))
    assert rig.motors.stats.late == 1
    assert all(s.fresh for s in states)


def test_fault_codes_surface(rig: Rig) -> None:
    rig.motors.enable()
    rig.robot.motors[1].faults.fault_code = 2
    states = rig.motors.cycle(hold(0.0))
    assert states[1].fault == 2 and states[1].fault_name == "over-current"
    assert [s.fault for i, s in enumerate(states) if i != 1] == [0] * 7


def test_zero_only_while_disabled_and_verified(rig: Rig) -> None:
    rig.motors.enable()
    with pytest.raises(MotorBusError, match="disable first"):
        rig.motors.zero()
    rig.motors.disable()
    before = rig.robot.positions
    result = rig.motors.zero(["FL-L", "BR-R"], timeout_s=2.0)
    assert set(result) == {"FL-L", "BR-R"} and all(abs(p) <= 0.02 for p in result.values())
    assert rig.robot.motors[0].zero_offset == pytest.approx(before[0], abs=1e-3)
    assert rig.robot.motors[1].zero_offset == 0.0
    states = rig.motors.cycle([MotorCommand.limp()] * 8)
    assert abs(states[0].q_motor) < 0.02
    assert states[1].q_motor == pytest.approx(before[1], abs=0.01)
    assert rig.motors.stats.missing == 0  # the post-zero silence is not a fault


def test_imu_frames_before_the_replies_are_in_latest(bare: Rig) -> None:
    bare.motors.cycle([MotorCommand.limp()] * 8)
    bare.robot.imu.set_measured(0.1, -0.2, 0.3, -0.4, 12.5)
    bare.robot.host.send_imu()
    assert not bare.motors.imu or not bare.motors.imu.latest().fresh  # one reader: nothing read yet
    time.sleep(0.05)  # the IMU frames are now on the bus, ahead of this cycle's replies
    bare.motors.cycle([MotorCommand.limp()] * 8)
    s = bare.motors.imu.latest() if bare.motors.imu else None
    assert s is not None and s.fresh
    assert (s.roll, s.pitch) == (pytest.approx(0.1, abs=0.005), pytest.approx(-0.2, abs=0.005))
    assert (s.roll_rate, s.pitch_rate) == (pytest.approx(0.3, abs=0.002), pytest.approx(-0.4, abs=0.002))
    assert s.t_sample == pytest.approx(12.5)
    assert bare.motors.stats.imu_frames == 4


def test_positions_unwrap_past_the_range(bare: Rig) -> None:
    # 0.2 rad per cycle up to 14 rad: the wire wraps at 12.5 rad (14.0 goes out as 14.0 - 25.0004)
    targets = [11.0 + 0.2 * k for k in range(16)]
    seen = []
    for target in targets:
        for m in bare.robot.motors:
            m.set_measured(target, 0.0, 0.0)
        seen.append(bare.motors.cycle([MotorCommand.limp()] * 8)[4].q_motor)
        time.sleep(0.002)
    assert seen == [pytest.approx(t, abs=0.001) for t in targets]
    for target in reversed(targets):  # and back down through the wrap
        for m in bare.robot.motors:
            m.set_measured(target, 0.0, 0.0)
        last = bare.motors.cycle([MotorCommand.limp()] * 8)[4].q_motor
        time.sleep(0.002)
    assert last == pytest.approx(11.0, abs=0.001)
    assert bare.motors.stats.implausible == 0


def test_nan_commands_are_counted_and_sent_limp(rig: Rig) -> None:
    rig.motors.enable()
    states = rig.motors.cycle([MotorCommand(q=float("nan"), kp=10.0, kd=0.2)] * 8)
    assert rig.motors.stats.invalid_commands == 8
    assert all(s.fresh for s in states)
    cmd = rig.robot.motors[0].command
    assert cmd.kp == 0.0 and cmd.kd == pytest.approx(0.2, abs=0.002)


def test_context_manager_leaves_motors_disabled(rig: Rig) -> None:
    with rig.motors as m:
        m.enable()
        m.cycle(hold(0.1))
    assert not any(m.enabled for m in rig.robot.motors)


def test_frame_tap_sees_every_frame_and_cannot_break_the_cycle(bare: Rig) -> None:
    seen: list[tuple[int, bool]] = []
    bare.motors.frame_tap = lambda msg, rx: seen.append((msg.arbitration_id, rx))
    bare.motors.cycle([MotorCommand.limp()] * 8)
    sent = [ident for ident, rx in seen if not rx]
    received = [ident for ident, rx in seen if rx]
    assert sent == [m.can_id for m in bare.robot.motor_configs] and received.count(0) == 8

    def broken(msg: can.Message, rx: bool) -> None:
        raise RuntimeError("disk full")

    bare.motors.frame_tap = broken
    states = bare.motors.cycle([MotorCommand.limp()] * 8)
    assert all(s.fresh for s in states) and bare.motors.stats.tap_errors == 16


def test_motor_bus_is_a_motor_backend(bare: Rig) -> None:
    from minitaur_hil.can.backend import MotorBackend

    assert isinstance(bare.motors, MotorBackend)
    backend: MotorBackend = bare.motors  # and statically: mypy checks this assignment
    assert len(backend.states()) == 8
