"""IMU calibration against the drivers' EmulatedImu on a virtual bus (the light rig): bias and offsets
recovered, motion and bad surfaces refused."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from minitaur_hil.calibration.apply import raw_motor_configs
from minitaur_hil.calibration.imu import RestLimits, calibrate_imu, pump_through_motor_bus
from minitaur_hil.calibration.model import ImuCalibration, default_calibration, provenance_now, with_imu
from minitaur_hil.calibration.refusal import CalibrationRefusedError
from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import ImuTruth, StandRig

LIMITS = RestLimits(duration_s=1.0, rate_hz=100.0)
BASE = default_calibration()
NOISE = 0.0003, 0.004  # angle (rad), rate (rad/s) noise std of a device at rest


@pytest.fixture
def rig_bus() -> Iterator[tuple[StandRig, MotorBus]]:
    with StandRig() as rig:
        bus = MotorBus(
            open_bus(rig.spec),
            raw_motor_configs(default_motor_configs()),
            reply_timeout_s=0.05,
            imu=Imu(),
            owns_bus=True,
        )
        with bus:
            yield rig, bus


def _reasons(error: CalibrationRefusedError) -> set[str]:
    return {p.reason for p in error.problems}


def test_gyro_bias_and_level_offsets_are_recovered(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    truth = ImuTruth(
        roll_offset=0.021,
        pitch_offset=-0.013,
        roll_rate_bias=0.0123,
        pitch_rate_bias=-0.0071,
        angle_noise_std=NOISE[0],
        rate_noise_std=NOISE[1],
    )
    rig.set_imu(truth)
    result = calibrate_imu(pump_through_motor_bus(bus), BASE, limits=LIMITS)
    imu = result.calibration.imu
    assert imu.roll_rate_bias == pytest.approx(truth.roll_rate_bias, abs=0.005)
    assert imu.pitch_rate_bias == pytest.approx(truth.pitch_rate_bias, abs=0.005)
    assert imu.roll_offset == pytest.approx(truth.roll_offset, abs=0.002)
    assert imu.pitch_offset == pytest.approx(truth.pitch_offset, abs=0.002)
    assert result.statistics.samples >= LIMITS.min_samples
    assert result.calibration.provenance.imu.method == "rest-average"
    assert result.calibration.motors == BASE.motors
    # Corrected readings of the same robot at rest are level and still.
    roll, pitch, roll_rate, pitch_rate = imu.correct(
        truth.roll_offset, truth.pitch_offset, truth.roll_rate_bias, truth.pitch_rate_bias
    )
    assert max(abs(roll), abs(pitch)) < 0.002 and max(abs(roll_rate), abs(pitch_rate)) < 0.005
    # The motors got zero-gain polls only and were never enabled.
    assert all(m.counters.specials == 0 and not m.enabled for m in rig.motors)


def test_axis_mapping_of_the_base_is_kept_and_applied(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    rig.set_imu(ImuTruth(roll_offset=0.02, pitch_offset=0.01, roll_rate_bias=0.008, pitch_rate_bias=0.0))
    rotated = with_imu(BASE, ImuCalibration(swap_roll_pitch=True, roll_sign=-1), provenance_now("manual"))
    imu = calibrate_imu(pump_through_motor_bus(bus), rotated, limits=LIMITS).calibration.imu
    assert imu.swap_roll_pitch and imu.roll_sign == -1
    # body roll = -(IMU pitch), body pitch = IMU roll
    assert imu.roll_offset == pytest.approx(-0.01, abs=0.002)
    assert imu.pitch_offset == pytest.approx(0.02, abs=0.002)
    assert imu.roll_rate_bias == pytest.approx(0.0, abs=0.005)
    assert imu.pitch_rate_bias == pytest.approx(0.008, abs=0.005)


def test_refuses_when_the_robot_rocks(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    rig.set_imu(ImuTruth(wobble_rad=0.01, wobble_hz=1.5, angle_noise_std=NOISE[0], rate_noise_std=NOISE[1]))
    with pytest.raises(CalibrationRefusedError, match="keep the robot still") as info:
        calibrate_imu(pump_through_motor_bus(bus), BASE, limits=LIMITS)
    assert _reasons(info.value) == {"moving"}


def test_refuses_a_slow_tilt(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    # Over 1 s: the last quarter's mean 3.75 mrad above the first's (> 3), std 1.4 mrad (< 2): drift, not rocking.
    rig.set_imu(ImuTruth(tilt_rad_s=0.005))
    with pytest.raises(CalibrationRefusedError, match="drifted") as info:
        calibrate_imu(pump_through_motor_bus(bus), BASE, limits=LIMITS)
    assert _reasons(info.value) == {"moving"}


def test_refuses_a_tilted_surface_and_a_broken_gyro(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    rig.set_imu(ImuTruth(pitch_offset=0.5, roll_rate_bias=0.3))
    with pytest.raises(CalibrationRefusedError) as info:
        calibrate_imu(pump_through_motor_bus(bus), BASE, limits=LIMITS)
    assert _reasons(info.value) == {"out-of-range"}
    assert "level surface" in str(info.value) and "check the gyro" in str(info.value)


def test_refuses_without_imu_frames(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    rig.imu.silent = True
    with pytest.raises(CalibrationRefusedError, match="CAN output enabled") as info:
        calibrate_imu(pump_through_motor_bus(bus), BASE, limits=RestLimits(duration_s=0.3))
    assert _reasons(info.value) == {"no-reply"}


def test_refuses_while_the_filter_is_invalid(rig_bus: tuple[StandRig, MotorBus]) -> None:
    rig, bus = rig_bus
    rig.set_imu(ImuTruth(filter_valid=False))
    with pytest.raises(CalibrationRefusedError, match="filter-invalid"):
        calibrate_imu(pump_through_motor_bus(bus), BASE, limits=RestLimits(duration_s=0.3))


def test_pump_needs_an_imu_on_the_bus() -> None:
    with StandRig() as rig:
        bus = MotorBus(open_bus(rig.spec), raw_motor_configs(default_motor_configs()), owns_bus=True)
        with bus, pytest.raises(ValueError, match="no Imu attached"):
            pump_through_motor_bus(bus)


def test_rest_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="positive"):
        RestLimits(duration_s=0.0)
