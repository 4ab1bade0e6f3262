"""Helpers shared by the tests that drive the in-process emulator: a robot config from overrides, and an
emulator put back to a clean state between tests (faults cleared, robot reset)."""

from __future__ import annotations

from typing import Any

from minitaur_hil.config import RobotConfig, parse_robot_config
from minitaur_hil.control.opened_robot import OpenedRobot


def merged_config(base: dict[str, Any], **sections: dict[str, Any]) -> RobotConfig:
    """``base`` with each section's keys overridden by ``sections``."""
    data = {key: dict(value) for key, value in base.items()}
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    return parse_robot_config(data)


def clean(robot: OpenedRobot) -> OpenedRobot:
    """Clear every fault knob and reset the emulated robot; returns it for use as a fixture value."""
    assert robot.emulator is not None
    robot.emulator.clear_faults()
    robot.emulator.reset()
    return robot
