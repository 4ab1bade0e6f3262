"""``minitaur_hil.target``: one resolver (robot file, bus spec, calibration) and the light rig it opens."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from minitaur_hil.calibration.model import (
    CalibrationError,
    default_calibration,
    load_calibration,
    save_calibration,
)
from minitaur_hil.can.motor_bus import MotorCommand
from minitaur_hil.can.spec import BusSpecError
from minitaur_hil.config import load_robot_config
from minitaur_hil.target import FROM_MOTOR_CONFIGS, SHIPPED_SOURCE, Emulation, connect, resolve_target

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_no_robot_is_the_emulated_robot_with_the_shipped_calibration() -> None:
    target = resolve_target(None)
    assert target.is_emulated and target.spec is None
    assert target.config == load_robot_config(None)
    assert target.calibration == default_calibration() and target.calibration_source == SHIPPED_SOURCE
    assert [m.can_id for m in target.motors] == [m.can_id for m in default_calibration().motors]
    assert str(Emulation.DEVICES) in target.describe() and str(Emulation.PHYSICS) in target.describe(
        Emulation.PHYSICS
    )


def test_a_bus_without_a_robot_file_uses_the_motor_configs() -> None:
    target = resolve_target(None, "virtual:elsewhere")
    assert target.spec == "virtual:elsewhere" and not target.is_emulated
    assert target.calibration_source == FROM_MOTOR_CONFIGS
    assert [m.direction for m in target.motors] == [m.direction for m in target.config.motors]
    with pytest.raises(BusSpecError):
        resolve_target(None, "pcan:usb1")


def test_a_calibration_file_wins_over_the_robot_files(tmp_path: Path) -> None:
    robot = EXAMPLES / "bench_robot.toml"
    if not robot.is_file():
        pytest.skip("examples/bench_robot.toml not in this checkout")
    config = load_robot_config(robot)
    assert config.calibration is not None
    assert resolve_target(robot).calibration == load_calibration(config.calibration)
    mine = tmp_path / "mine.toml"
    moved = load_calibration(config.calibration)
    moved = moved.model_copy(update={"motors": [m.model_copy(update={"offset": 0.25}) for m in moved.motors]})
    save_calibration(moved, mine)
    target = resolve_target(robot, calibration=mine)
    assert target.calibration_source == str(mine) and all(m.offset == 0.25 for m in target.motors)


def test_a_calibration_not_written_yet_is_an_error_except_for_the_calibration_procedures(
    tmp_path: Path,
) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text('calibration = "not-yet.toml"\n', encoding="utf-8")
    with pytest.raises(CalibrationError, match=r"not-yet\.toml"):
        resolve_target(robot)
    target = resolve_target(robot, uncalibrated_ok=True)
    assert target.is_emulated and target.calibration_source == SHIPPED_SOURCE


def test_the_light_rig_is_the_same_robot_the_emulator_starts_as() -> None:
    """Every joint at π/2 (the emulator's start pose), read through the calibration in force."""
    target = resolve_target(None)
    with connect(target) as conn:
        assert conn.rig is not None and conn.rig.motor_configs == target.motors
        with conn.motor_bus(reply_timeout_s=0.05) as motors:
            states = motors.cycle([MotorCommand.limp()] * len(target.motors))
        raw = [m.direction * math.pi / 2 + m.offset for m in target.motors]
        assert [s.q for s in states] == pytest.approx([math.pi / 2] * 8, abs=1e-3)
        assert [s.q_motor for s in states] == pytest.approx(raw, abs=1e-3)


# -- issue 25: a calibration belongs to one robot --------------------------------------------------------------


def _foreign(tmp_path: Path) -> tuple[Path, Path]:
    """A robot file named ``mine`` whose calibration is someone else's robot's."""
    cal = default_calibration().model_copy(update={"robot": "someone-elses"})
    save_calibration(cal, tmp_path / "theirs.toml")
    robot = tmp_path / "robot.toml"
    robot.write_text('name = "mine"\ncalibration = "theirs.toml"\n', encoding="utf-8")
    return robot, tmp_path / "theirs.toml"


def test_a_calibration_of_another_robot_is_refused_naming_both(tmp_path: Path) -> None:
    robot, theirs = _foreign(tmp_path)
    for uncalibrated_ok in (False, True):
        with pytest.raises(CalibrationError, match="'someone-elses', not of 'mine'") as info:
            resolve_target(robot, uncalibrated_ok=uncalibrated_ok)
        assert "theirs.toml" in str(info.value) and "set robot = 'mine'" in str(info.value)
    # Named directly (``--from``), too: for the built-in emulated robot, and for a robot file.
    with pytest.raises(CalibrationError, match="not of 'emulated-minitaur'"):
        resolve_target(None, calibration=theirs)
    with pytest.raises(CalibrationError, match="not of 'mine'"):
        resolve_target(robot, calibration=theirs)


def test_every_shipped_robot_file_agrees_with_its_calibration() -> None:
    examples = sorted(EXAMPLES.glob("*.toml"))
    assert examples
    for path in [None, *examples]:
        target = resolve_target(path)
        assert target.calibration.robot == target.config.name, path
    # The built-in emulated robot's own calibration is the shipped file, as it is.
    assert default_calibration().robot == load_robot_config(None).name
    assert resolve_target(None).calibration == default_calibration()
