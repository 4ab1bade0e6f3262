"""Calibration against the pybullet emulator (lockstep), the robot on a stand: hidden encoder offsets and a
flipped motor in the emulator's motor configs, a tilted and biased IMU; calibration must recover the offsets
within 0.01 rad and the gyro bias within 0.005 rad/s, and detect the flipped direction."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

pytest.importorskip("pybullet")

from minitaur_hil.calibration.apply import apply_to_motor_configs, raw_motor_configs
from minitaur_hil.calibration.emulator_stand import (
    EmulatorObserver,
    install_imu_bias,
    mount_on_stand,
    true_joint_angles,
)
from minitaur_hil.calibration.imu import RestLimits, calibrate_imu, pump_through_motor_bus
from minitaur_hil.calibration.model import default_calibration
from minitaur_hil.calibration.motors import DirectionCheckSettings, ReadingLimits, calibrate_motors
from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.emulator import Emulator, EmulatorConfig

BASE = default_calibration()
HIDDEN_OFFSETS = {
    "FL-L": 0.31,
    "FL-R": -0.42,
    "BL-L": 1.05,
    "BL-R": 0.0,
    "FR-L": -0.77,
    "FR-R": 0.2,
    "BR-L": 0.55,
    "BR-R": -1.3,
}
FLIPPED = "BR-L"
IMU_BIAS = {
    "roll_offset": 0.015,
    "pitch_offset": -0.011,
    "roll_rate_bias": 0.0123,
    "pitch_rate_bias": -0.0081,
}


@pytest.fixture(scope="module")
def emulated() -> Iterator[tuple[Emulator, MotorBus, dict[str, float]]]:
    truth = [
        m.model_copy(
            update={
                "offset": HIDDEN_OFFSETS[m.name],
                "direction": -m.direction if m.name == FLIPPED else m.direction,
            }
        )
        for m in default_motor_configs()
    ]
    emulator = Emulator(
        EmulatorConfig(can=f"virtual:calibration-{uuid.uuid4().hex}", natnet=False, motors=truth)
    )
    install_imu_bias(emulator, **IMU_BIAS)
    with emulator:
        mount_on_stand(emulator)
        # The bus knows only what the shipped emulated calibration says (no offsets, the usual directions).
        configs = raw_motor_configs(apply_to_motor_configs(BASE, default_motor_configs()))
        with MotorBus(
            open_bus(emulator.can_spec), configs, reply_timeout_s=0.25, imu=Imu(), owns_bus=True
        ) as bus:
            for _ in range(25):  # 0.5 s of sim time: the legs come to rest with the toes on the ground
                bus.cycle([MotorCommand.limp()] * len(configs))
            yield emulator, bus, true_joint_angles(emulator)


def test_motor_offsets_recovered_and_flipped_direction_detected(
    emulated: tuple[Emulator, MotorBus, dict[str, float]],
) -> None:
    emulator, bus, pose = emulated
    # The toes rest on the ground, so the check closes each leg a little (toe up) rather than opening it.
    check = DirectionCheckSettings(step_rad=-0.1, duration_s=0.2, settle_s=0.1, rate_hz=200.0)
    result = calibrate_motors(
        bus,
        BASE,
        pose=pose,  # the reference pose: where the stand holds the legs (known from the physics)
        limits=ReadingLimits(samples=20, rate_hz=200.0),
        direction_check=check,
        observer=EmulatorObserver(emulator),
        confirm_motion=lambda _message: True,
    )
    assert result.flipped() == [FLIPPED]
    for motor in result.calibration.motors:
        assert motor.offset == pytest.approx(HIDDEN_OFFSETS[motor.name], abs=0.01), motor.name
        assert motor.direction_verified
    assert result.calibration.motor(FLIPPED).direction == -BASE.motor(FLIPPED).direction
    assert not any(m.enabled for m in emulator.motors)
    # Applied to the bus, the calibration reads the physics' joint angles.
    configs = apply_to_motor_configs(result.calibration, default_motor_configs())
    states = MotorBus(open_bus(emulator.can_spec), configs, reply_timeout_s=0.25, owns_bus=True)
    with states as calibrated:
        read = {s.name: s.q for s in calibrated.cycle([MotorCommand.limp()] * len(configs))}
    for name, angle in true_joint_angles(emulator).items():
        assert read[name] == pytest.approx(angle, abs=0.01), name


def test_imu_bias_and_mounting_tilt_recovered(emulated: tuple[Emulator, MotorBus, dict[str, float]]) -> None:
    emulator, bus, _pose = emulated
    roll, pitch, _, _ = emulator.world.imu()  # the base is fixed: true rates are zero
    result = calibrate_imu(pump_through_motor_bus(bus), BASE, limits=RestLimits(duration_s=1.0))
    imu = result.calibration.imu
    assert imu.roll_rate_bias == pytest.approx(IMU_BIAS["roll_rate_bias"], abs=0.005)
    assert imu.pitch_rate_bias == pytest.approx(IMU_BIAS["pitch_rate_bias"], abs=0.005)
    assert imu.roll_offset == pytest.approx(roll + IMU_BIAS["roll_offset"], abs=0.002)
    assert imu.pitch_offset == pytest.approx(pitch + IMU_BIAS["pitch_offset"], abs=0.002)
