"""Helpers shared by the tests that drive the in-process emulator: a robot config from overrides, and an
emulator put back to a clean state between tests (faults cleared, robot reset)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from minitaur_hil.config import RobotConfig, parse_robot_config
from minitaur_hil.control.opened_robot import OpenedRobot, open_robot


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


def robot_fixtures(
    base: dict[str, Any],
) -> tuple[Callable[..., RobotConfig], Callable[..., Any], Callable[..., Any]]:
    """``config, robot, fresh = robot_fixtures(BASE)`` in a test module: ``config(**sections)`` merges into
    ``base``, ``robot`` is one emulated robot per module, ``fresh`` the same robot reset for each test."""

    def config(**sections: Any) -> RobotConfig:
        return merged_config(base, **sections)

    @pytest.fixture(scope="module")
    def robot() -> Iterator[OpenedRobot]:
        with open_robot(config()) as session:
            yield session

    @pytest.fixture
    def fresh(robot: OpenedRobot) -> OpenedRobot:
        return clean(robot)

    return config, robot, fresh
