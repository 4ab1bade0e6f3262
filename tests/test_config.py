"""Robot config: defaults are the built-in emulator; every bad field is named with its allowed range."""

from __future__ import annotations

from pathlib import Path

import pytest

from minitaur_hil.can.config import MotorConfig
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
