"""``can.probe``: probing CAN IDs and the fault-watching hold, against the light rig."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorBusError, MotorState
from minitaur_hil.can.probe import hold_pose, scan_ids
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig


@pytest.fixture
def rig() -> Iterator[StandRig]:
    with StandRig(RigSettings(pose=1.2)) as stand:
        yield stand


@pytest.fixture
def motors(rig: StandRig) -> Iterator[MotorBus]:
    with MotorBus(
        open_bus(rig.spec), rig.motor_configs, reply_timeout_s=0.05, imu=Imu(), owns_bus=True
    ) as bus:
        yield bus


def test_scan_finds_every_motor_and_only_them(rig: StandRig) -> None:
    bus = open_bus(rig.spec)
    try:
        ranges = {m.can_id: m.ranges for m in rig.motor_configs}
        found = scan_ids(bus, range(6, 18), ranges=ranges, reply_timeout_s=0.05)
    finally:
        bus.shutdown()
    assert sorted(found) == [m.can_id for m in rig.motor_configs]
    first = rig.motor_configs[0]
    reply = found[first.can_id]
    assert reply.reply_id == first.reply_id and reply.dlc == 8
    # the raw reading: the motor side, direction * joint + offset
    assert reply.position == pytest.approx(first.direction * 1.2 + first.offset, abs=1e-3)


def test_scan_of_silent_ids_finds_nothing(rig: StandRig) -> None:
    for motor in rig.motors:
        motor.faults.silent = True
    bus = open_bus(rig.spec)
    try:
        assert scan_ids(bus, range(8, 10), reply_timeout_s=0.01) == {}
    finally:
        bus.shutdown()


def test_hold_keeps_the_pose_and_disables(rig: StandRig, motors: MotorBus) -> None:
    seen: list[list[MotorState]] = []
    result = hold_pose(motors, kp=2.0, kd=0.1, duration_s=0.2, rate_hz=100.0, on_cycle=seen.append)
    assert len(seen) >= 5 and not result.faults and not result.unconfirmed and not result.interrupted
    assert all(s.q == pytest.approx(1.2, abs=0.02) for s in result.states)
    assert not rig.any_enabled()


def test_hold_stops_at_the_first_fault_and_still_disables(rig: StandRig, motors: MotorBus) -> None:
    rig.motors[3].faults.fault_code = 1
    result = hold_pose(motors, kp=2.0, kd=0.1, duration_s=5.0, rate_hz=100.0)
    assert result.faults == [f"{rig.motor_configs[3].name}: over-temperature"]
    assert not rig.any_enabled()


def test_hold_refuses_when_a_motor_does_not_answer(rig: StandRig, motors: MotorBus) -> None:
    rig.motors[5].faults.silent = True
    with pytest.raises(MotorBusError):
        hold_pose(motors, kp=2.0, kd=0.1, duration_s=0.1, rate_hz=100.0)
    assert not rig.any_enabled()
