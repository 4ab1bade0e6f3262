"""Exit-path matrix against the pybullet emulator: every way an episode can end leaves every emulated motor
disabled (``EmulatedMotor.enabled`` is False on all eight), and the loop reports the right reason.

One lockstep emulator for the module (pybullet start-up is the expensive part), reset and cleared per case.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from minitaur_hil.can.motor_bus import MotorBusError
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.opened_robot import OpenedRobot
from minitaur_hil.safety.reasons import ReasonCode
from tests.emulated_robot import robot_fixtures

pytest.importorskip("pybullet")

BASE: dict[str, Any] = {
    "gains": {"stand_ramp_s": 0.1},
    "safestop": {"damping_s": 0.1},
    "episode": {"max_steps": 10},
}

config, robot, fresh = robot_fixtures(BASE)


def all_disabled(robot: OpenedRobot) -> bool:
    assert robot.emulator is not None
    return not any(m.enabled for m in robot.emulator.motors)


def zeros(_: np.ndarray) -> np.ndarray:
    return np.zeros(8)


def after_calls(n: int, action: Callable[[], object]) -> Callable[[np.ndarray], np.ndarray]:
    calls = [0]

    def policy(_: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if calls[0] == n:
            action()
        return np.zeros(8)

    return policy


def raise_(exc: BaseException) -> Callable[[], object]:
    def go() -> object:
        raise exc

    return go


ReturnCase = tuple[
    str, dict[str, Any], Callable[[OpenedRobot, ControlLoop], Callable[[np.ndarray], np.ndarray]]
]

RETURNING: list[ReturnCase] = [
    ("time_limit", {}, lambda r, loop: zeros),
    ("fall_tilt", {"safety": {"fall_pitch_rad": 1e-4, "fall_roll_rad": 1e-4}}, lambda r, loop: zeros),
    ("operator_stop", {}, lambda r, loop: after_calls(3, lambda: loop.operator.request("key"))),
    ("non_finite", {}, lambda r, loop: lambda x: np.full(8, np.nan)),
    (
        "can_timeout",
        {},
        lambda r, loop: after_calls(2, lambda: r.emulator and r.emulator.set_fault("silent", True, 2)),
    ),
    (
        "mocap_stale",
        {},
        lambda r, loop: after_calls(2, lambda: r.emulator and r.emulator.set_fault("mocap_loss", True)),
    ),
    (
        "motor_fault",
        {},
        lambda r, loop: after_calls(2, lambda: r.emulator and r.emulator.set_fault("fault_code", 2, 5)),
    ),
    (
        "imu_timeout",
        {},
        lambda r, loop: after_calls(2, lambda: r.emulator and r.emulator.set_fault("imu_dropout", True)),
    ),
    ("workspace", {"safety": {"workspace_x_m": [0.5, 1.0]}}, lambda r, loop: zeros),
    (
        "joint_limit",
        {"legs": {"joint_min_rad": 2.6}, "safety": {"joint_margin_rad": 0.0}},
        lambda r, loop: zeros,
    ),
]


@pytest.mark.parametrize(("expected", "sections", "make_policy"), RETURNING, ids=[c[0] for c in RETURNING])
def test_returning_paths_disable_every_motor(
    fresh: OpenedRobot,
    expected: str,
    sections: dict[str, Any],
    make_policy: Callable[[OpenedRobot, ControlLoop], Callable[[np.ndarray], np.ndarray]],
) -> None:
    cfg = config(**sections)
    loop = ControlLoop(cfg, fresh.io, fresh.clock)
    result = loop.run_episode(make_policy(fresh, loop))
    assert result.reason.value == expected, result.event
    assert result.safe_stop is not None and result.safe_stop.damping_cycles > 0
    assert all_disabled(fresh)


RaisingCase = tuple[str, type[BaseException], Callable[[], object]]

RAISING: list[RaisingCase] = [
    ("exception", RuntimeError, raise_(RuntimeError("policy bug"))),
    ("keyboard_interrupt", KeyboardInterrupt, raise_(KeyboardInterrupt())),
    ("system_exit", SystemExit, lambda: sys.exit(4)),
]


@pytest.mark.parametrize(("name", "exc_type", "action"), RAISING, ids=[c[0] for c in RAISING])
def test_raising_paths_disable_every_motor(
    fresh: OpenedRobot, name: str, exc_type: type[BaseException], action: Callable[[], object]
) -> None:
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    with pytest.raises(exc_type):
        loop.run_episode(after_calls(3, action))
    report = loop.safestop.last_report
    assert report is not None and report.confirmed
    expected = ReasonCode.OPERATOR_STOP if exc_type is KeyboardInterrupt else ReasonCode.EXCEPTION
    assert report.reason is expected
    assert all_disabled(fresh)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["sigterm", "sighup"])
def test_a_stop_signal_ends_the_episode_through_safestop(fresh: OpenedRobot, sig: signal.Signals) -> None:
    """SIGHUP too: a dropped ssh session must park the robot, not leave it to its watchdog (issue 25.4)."""
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    with loop.operator.signals():
        result = loop.run_episode(after_calls(3, lambda: os.kill(os.getpid(), sig)))
    assert result.reason is ReasonCode.OPERATOR_STOP and result.event is not None
    assert sig.name.lower() in result.event.message
    assert all_disabled(fresh)


def test_ctrl_c_with_handler_ends_the_episode(fresh: OpenedRobot) -> None:
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    with loop.operator.signals():
        result = loop.run_episode(after_calls(3, lambda: os.kill(os.getpid(), signal.SIGINT)))
    assert result.reason is ReasonCode.OPERATOR_STOP
    assert all_disabled(fresh)


def test_enable_failure_leaves_motors_disabled(fresh: OpenedRobot) -> None:
    assert fresh.emulator is not None
    fresh.emulator.set_fault("silent", True, "BR-R")
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    with pytest.raises(MotorBusError):
        loop.run_episode(zeros)
    assert loop.safestop.last_report is not None
    assert all_disabled(fresh)


def test_stand_exit_by_operator(fresh: OpenedRobot) -> None:
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    loop.operator.request("key")
    result = loop.stand()
    assert result.reason is ReasonCode.OPERATOR_STOP
    assert all_disabled(fresh)
