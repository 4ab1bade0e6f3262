"""Robot config: defaults are the built-in emulator; every bad field is named with its allowed range."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from minitaur_hil.can.config import MotorConfig, default_motor_configs
from minitaur_hil.cli.main import app
from minitaur_hil.config import (
    RobotConfig,
    RobotConfigError,
    config_hash,
    load_robot_config,
    parse_robot_config,
)

REPO = Path(__file__).resolve().parent.parent


def test_none_is_the_builtin_emulator() -> None:
    cfg = load_robot_config(None)
    assert cfg.mode == "emulator" and cfg.is_emulated
    assert cfg.rates.policy_hz == 50.0
    assert cfg.episode.max_steps == 500
    assert len(cfg.motors) == 8 and all(isinstance(m, MotorConfig) for m in cfg.motors)
    assert (cfg.reward.w_forward, cfg.reward.w_accel, cfg.reward.w_roll, cfg.reward.w_front) == (
        1.0,
        0.05,
        0.5,
        1.0,
    )
    assert cfg.reward.front_threshold_rad == -0.3


def test_out_of_range_names_field_and_range() -> None:
    with pytest.raises(RobotConfigError) as info:
        parse_robot_config({"safety": {"fall_roll_rad": 5.0}, "rates": {"policy_hz": 0}})
    problems = info.value.problems
    assert any(p.startswith("safety.fall_roll_rad:") and "0.0 < x <= 1.6" in p for p in problems)
    assert any(p.startswith("rates.policy_hz:") and "1.0 <= x <= 1000.0" in p for p in problems)


def test_unknown_key_is_named() -> None:
    with pytest.raises(RobotConfigError) as info:
        parse_robot_config({"safety": {"fall_rol_rad": 0.3}})
    assert info.value.problems[0].startswith("safety.fall_rol_rad:")


def test_cross_field_checks() -> None:
    with pytest.raises(RobotConfigError, match=r"legs.joint_min_rad"):
        parse_robot_config({"legs": {"joint_min_rad": 3.0, "joint_max_rad": 1.0}})
    with pytest.raises(RobotConfigError, match=r"safety.workspace_x_m"):
        parse_robot_config({"safety": {"workspace_x_m": [2.0, 1.0]}})
    with pytest.raises(RobotConfigError, match=r"motors: .*exactly 8"):
        parse_robot_config({"motors": [{"name": "a", "can_id": 8}]})


def test_hardware_requires_calibration_real_bus_and_mocap() -> None:
    with pytest.raises(RobotConfigError, match="calibration"):
        parse_robot_config(
            {"mode": "hardware", "bus": {"spec": "socketcan:can0"}, "mocap": {"url": "natnet://h:1"}}
        )
    with pytest.raises(RobotConfigError, match=r"bus\.spec"):
        parse_robot_config({"mode": "hardware", "calibration": "c.toml", "mocap": {"url": "natnet://h:1"}})
    with pytest.raises(RobotConfigError, match=r"mocap\.url"):
        parse_robot_config({"mode": "hardware", "calibration": "c.toml", "bus": {"spec": "socketcan:can0"}})


def test_toml_file_relative_calibration_and_bad_toml(tmp_path: Path) -> None:
    good = tmp_path / "robot.toml"
    good.write_text('name = "bench"\ncalibration = "cal.toml"\n[rates]\nbus_multiple = 4\n', encoding="utf-8")
    cfg = load_robot_config(good)
    assert cfg.calibration == tmp_path / "cal.toml"
    assert cfg.rates.bus_hz == 200.0
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n", encoding="utf-8")
    with pytest.raises(RobotConfigError, match="not valid TOML"):
        load_robot_config(bad)
    with pytest.raises(RobotConfigError, match="cannot read"):
        load_robot_config(tmp_path / "missing.toml")


def test_examples_load() -> None:
    examples = sorted((REPO / "examples").glob("*.toml"))
    assert examples, "examples/*.toml missing"
    for path in examples:
        assert isinstance(load_robot_config(path), RobotConfig)


def test_hash_changes_with_content() -> None:
    a = config_hash(RobotConfig())
    assert a == config_hash(load_robot_config(None))
    assert a != config_hash(parse_robot_config({"gains": {"kp": 3.0}}))


def test_buses() -> None:
    left = ["FL-L", "FL-R", "BL-L", "BL-R"]
    right = ["FR-L", "FR-R", "BR-L", "BR-R"]
    hardware = {"mode": "hardware", "calibration": "c.toml", "mocap": {"required": False}}
    two = [
        {"name": "a", "spec": "socketcan:can0", "motors": left, "imu": True},
        {"name": "b", "spec": "socketcan:can1", "motors": right, "imu": False},
    ]
    cfg = parse_robot_config({**hardware, "buses": two})
    assert cfg.bus.name == "a" and cfg.bus_motors(cfg.buses[1]) == right
    with pytest.raises(RobotConfigError, match="not both"):
        parse_robot_config({**hardware, "buses": two, "bus": {"spec": "socketcan:can0"}})
    overlap = [two[0], {**two[1], "motors": [*right[:3], "FL-L"]}]
    with pytest.raises(RobotConfigError, match="exactly one bus"):
        parse_robot_config({**hardware, "buses": overlap})
    with pytest.raises(RobotConfigError, match="exactly one bus must carry the IMU"):
        parse_robot_config({**hardware, "buses": [two[0], {**two[1], "imu": True}]})
    with pytest.raises(RobotConfigError, match="emulator serves one bus"):
        parse_robot_config({"buses": [{**two[0], "spec": "virtual:x"}, {**two[1], "spec": "virtual:y"}]})
    assert parse_robot_config({"bus": {"spec": "virtual:z"}}).bus.spec == "virtual:z"


def _motors_with(index: int, **changes: Any) -> list[dict[str, Any]]:
    motors = [m.model_dump() for m in default_motor_configs()]
    motors[index] = {**motors[index], **changes}
    return motors


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"temperature_scale": math.nan}, "motors.3.temperature_scale"),
        ({"temperature_scale": 0.0}, "motors.3.temperature_scale"),
        ({"temperature_scale": -1.0}, "motors.3.temperature_scale"),
        ({"temperature_offset": math.inf}, "motors.3.temperature_offset"),
        ({"offset": math.nan}, "motors.3.offset"),
        ({"ranges": {"p_max": math.inf}}, "motors.3.ranges.p_max"),
        ({"ranges": {"kd_max": math.nan}}, "motors.3.ranges.kd_max"),
    ],
)
def test_motor_scales_and_limits_must_be_finite_and_in_range(changes: dict[str, Any], field: str) -> None:
    """Issue 14.1: NaN (or 0) in a motor's conversions blinded the over-temperature watchdog."""
    with pytest.raises(RobotConfigError) as info:
        parse_robot_config({"motors": _motors_with(3, **changes)})
    assert any(p.startswith(f"{field}:") for p in info.value.problems), info.value.problems


def test_imu_staleness_must_be_finite() -> None:
    with pytest.raises(RobotConfigError, match=r"imu\.stale_after_s"):
        parse_robot_config({"imu": {"stale_after_s": math.inf}})


def test_a_temperature_mapping_that_can_never_reach_the_limit_is_refused() -> None:
    # 255 × 0.2 = 51 °C full scale: a motor could never read above the 80 °C limit.
    with pytest.raises(
        RobotConfigError, match=r"motors\.2\.temperature_scale: motor BL-L reads at most 51\.0"
    ):
        parse_robot_config({"motors": _motors_with(2, temperature_scale=0.2)})
    # The same mapping is fine with a limit it can reach, and a 6-byte motor has no mapping to check.
    parse_robot_config(
        {"motors": _motors_with(2, temperature_scale=0.2), "safety": {"motor_temperature_max_c": 50}}
    )
    parse_robot_config({"motors": _motors_with(2, temperature_scale=0.2, reply_len=6)})


def test_temperature_check_is_switched_off_only_explicitly(tmp_path: Path) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text('[safety]\nmotor_temperature_max_c = "off"\n', encoding="utf-8")
    assert load_robot_config(robot).safety.motor_temperature_max_c is None
    with pytest.raises(RobotConfigError, match=r"safety\.motor_temperature_max_c"):
        parse_robot_config({"safety": {"motor_temperature_max_c": math.nan}})


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ('[bus]\nspec = "socketcan:can0"\n', "bus 'main' spec 'socketcan:can0'"),
        ('mode = "emulator"\n[mocap]\nurl = "natnet://192.168.1.10:1510"\n', "mocap.url"),
    ],
)
def test_a_file_naming_real_hardware_never_runs_the_emulator(tmp_path: Path, text: str, named: str) -> None:
    """Issue 14.4: without mode = "hardware" such a file silently trained the built-in emulator."""
    robot = tmp_path / "robot.toml"
    robot.write_text(text, encoding="utf-8")
    with pytest.raises(RobotConfigError) as info:
        load_robot_config(robot)
    (problem,) = info.value.problems
    assert problem.startswith("mode:") and named in problem
    assert 'set mode = "hardware"' in problem and "remove bus.spec and mocap.url" in problem
    result = CliRunner().invoke(app, ["train", "--robot", str(robot), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "mode" in result.output and not (tmp_path / "run").exists()
    # The emulator's own virtual bus names no hardware.
    assert parse_robot_config({"bus": {"spec": "virtual:bench"}}).is_emulated


def test_a_robot_file_that_is_not_utf8_names_the_file(tmp_path: Path) -> None:
    """Issue 14.13: a Latin-1 robot file gave a UnicodeDecodeError traceback."""
    robot = tmp_path / "robot.toml"
    robot.write_bytes('name = "bench"  # Müller\n'.encode("latin-1"))
    with pytest.raises(RobotConfigError) as info:
        load_robot_config(robot)
    assert info.value.source == str(robot) and "not UTF-8" in info.value.problems[0]
    result = CliRunner().invoke(app, ["train", "--robot", str(robot), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "not UTF-8" in " ".join(result.output.split()), result.output
