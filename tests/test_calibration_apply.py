"""Applying a calibration to the drivers' MotorConfigs and IMU readings; the emulated file matches the drivers."""

from __future__ import annotations

from pathlib import Path

import pytest

from minitaur_hil.calibration.apply import (
    apply_to_motor_configs,
    calibration_from_motor_configs,
    mit_ranges,
    range_set_of,
    raw_motor_configs,
)
from minitaur_hil.calibration.model import (
    BUILTIN_RANGE_SETS,
    Calibration,
    CalibrationError,
    default_calibration,
    provenance_now,
    shipped_calibration,
)
from minitaur_hil.can.config import ImuConfig, MitRanges, check_unique_ids, default_motor_configs
from minitaur_hil.resources import data_dir
from minitaur_hil.target import resolve_target


def test_emulated_calibration_agrees_with_the_drivers_defaults() -> None:
    configs = default_motor_configs()
    applied = apply_to_motor_configs(default_calibration(), configs)
    assert applied == configs


def test_apply_takes_ids_directions_offsets_and_ranges_and_keeps_wiring() -> None:
    cal = shipped_calibration("example_bench.toml")
    configs = [
        m.model_copy(update={"reply_len": 6, "temperature_offset": -40.0}) for m in default_motor_configs()
    ]
    applied = apply_to_motor_configs(cal, configs)
    check_unique_ids(applied)
    for config, result in zip(configs, applied, strict=True):
        entry = cal.motor(config.name)
        assert (result.can_id, result.direction, result.offset) == (
            entry.can_id,
            entry.direction,
            entry.offset,
        )
        assert result.ranges.v_max == 22.5
        assert (result.reply_len, result.temperature_offset, result.reply_id) == (6, -40.0, config.reply_id)
        # Same convention on both sides: motor = direction * joint + offset.
        assert entry.motor_from_joint(0.4) == pytest.approx(result.direction * 0.4 + result.offset)


def test_apply_refuses_a_calibration_of_other_motors() -> None:
    cal = default_calibration()
    configs = [*default_motor_configs()[:7], default_motor_configs()[7].model_copy(update={"name": "TAIL"})]
    with pytest.raises(CalibrationError, match=r"missing \['TAIL'\], not on the robot \['BR-R'\]"):
        apply_to_motor_configs(cal, configs)


def test_apply_refuses_a_can_id_equal_to_the_reply_id() -> None:
    # The robot config has FL-L on ID 30 replying on 8; the calibration moves FL-L's commands onto 8.
    configs = [
        m.model_copy(update={"can_id": 30, "reply_id": 8}) if m.name == "FL-L" else m
        for m in default_motor_configs()
    ]
    with pytest.raises(CalibrationError, match="motor FL-L: calibration gives an invalid config"):
        apply_to_motor_configs(default_calibration(), configs)


def test_range_conversions_round_trip() -> None:
    for ranges in BUILTIN_RANGE_SETS.values():
        assert range_set_of(mit_ranges(ranges)) == ranges
    with pytest.raises(CalibrationError, match="kp_min/kd_min"):
        range_set_of(MitRanges(kp_min=1.0))


def test_raw_configs_report_motor_side_values() -> None:
    raw = raw_motor_configs(default_motor_configs())
    assert all(m.direction == 1 and m.offset == 0.0 for m in raw)
    assert [m.can_id for m in raw] == [m.can_id for m in default_motor_configs()]


def test_calibration_from_configs_names_custom_ranges() -> None:
    configs = default_motor_configs()
    odd = MitRanges(v_min=-22.5, v_max=22.5, t_min=-12.0, t_max=12.0)
    configs[2] = configs[2].model_copy(update={"ranges": odd, "offset": 0.25})
    configs[3] = configs[3].model_copy(update={"ranges": odd})
    cal = calibration_from_motor_configs(configs, robot="r", record=provenance_now("test"))
    assert cal.motor("FL-L").range_set == "mit-default"
    assert cal.motor("BL-L").range_set == cal.motor("BL-R").range_set == "bl-l-ranges"
    assert apply_to_motor_configs(cal, configs) == configs


# -- issue 25: a calibration's CAN ID override is checked as the robot file's IDs are ----------------------


def _moved(cal: Calibration, **ids: int) -> Calibration:
    """``cal`` with motors moved to other CAN IDs, built past the file's own checks (as code may build one)."""
    motors = [m.model_copy(update={"can_id": ids[m.name]}) if m.name in ids else m for m in cal.motors]
    return cal.model_copy(update={"motors": motors})


def test_apply_refuses_a_motor_moved_onto_an_imu_identifier() -> None:
    imu = ImuConfig()
    assert 0x05 in imu.ids()  # the Xsens SampleTime identifier
    with pytest.raises(CalibrationError, match=r"motor FL-L on CAN ID 0x05 .*IMU"):
        apply_to_motor_configs(_moved(default_calibration(), **{"FL-L": 0x05}), default_motor_configs(), imu)
    # An IMU with other identifiers leaves 0x05 free; no IMU at all, too.
    other = ImuConfig(sample_time_id=0x105)
    assert apply_to_motor_configs(
        _moved(default_calibration(), **{"FL-L": 0x05}), default_motor_configs(), other
    )
    assert apply_to_motor_configs(
        _moved(default_calibration(), **{"FL-L": 0x05}), default_motor_configs(), None
    )


def test_apply_refuses_two_motors_on_one_can_id() -> None:
    cal = _moved(default_calibration(), **{"BR-R": 0x08})  # FL-L's
    with pytest.raises(CalibrationError, match=r"motors FL-L and BR-R both on CAN ID 0x08"):
        apply_to_motor_configs(cal, default_motor_configs())


def test_the_resolver_refuses_a_calibration_that_moves_a_motor_onto_the_imu(tmp_path: Path) -> None:
    text = data_dir("calibration").joinpath("emulated.toml").read_text(encoding="utf-8")
    (tmp_path / "cal.toml").write_text(text.replace("can_id = 9\n", "can_id = 1\n"), encoding="utf-8")
    robot = tmp_path / "robot.toml"
    robot.write_text('calibration = "cal.toml"\n', encoding="utf-8")
    with pytest.raises(CalibrationError, match=r"motor FL-R on CAN ID 0x01 \(1\)"):
        resolve_target(robot)
