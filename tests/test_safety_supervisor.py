"""Every watchdog: trips past its config threshold with its reason code and a log entry, and not before."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import pytest

from minitaur_hil.config import LegConfig, SafetyConfig
from minitaur_hil.safety.reasons import ReasonCode
from minitaur_hil.safety.supervisor import SafetySnapshot, Supervisor

SAFETY = SafetyConfig()
LEGS = LegConfig()


def healthy(**changes: Any) -> SafetySnapshot:
    snap = SafetySnapshot(
        t=1.0,
        motor_q=np.full(8, 2.0),
        motor_fresh=(True,) * 8,
        motor_fault=(0,) * 8,
        motor_temperature=np.full(8, 35.0),
        roll=0.0,
        pitch=0.0,
        imu_age_s=0.002,
        mocap_pos=(0.0, 0.0, 0.18),
        mocap_tracked=True,
        mocap_age_s=0.01,
        link_silent_s=0.1,
    )
    return dataclasses.replace(snap, **changes)


def supervisor(**safety: Any) -> Supervisor:
    return Supervisor(SafetyConfig(**safety), LEGS)


def assert_trips(
    sup: Supervisor, snap: SafetySnapshot, reason: ReasonCode, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="minitaur_hil.safety"):
        event = sup.check(snap)
    assert event is not None and event.reason is reason, event
    assert sup.events[-1] is event
    assert reason.value in caplog.text
    message = event.to_message()
    assert message["reason"] == reason.value and message["terminal"] == reason.terminal


def test_healthy_snapshot_passes() -> None:
    assert supervisor().check(healthy()) is None


def test_fall_tilt_roll_and_pitch(caplog: pytest.LogCaptureFixture) -> None:
    assert supervisor().check(healthy(roll=0.49, pitch=-0.49)) is None
    assert_trips(supervisor(), healthy(pitch=-0.51), ReasonCode.FALL_TILT, caplog)
    assert_trips(supervisor(fall_roll_rad=0.2), healthy(roll=0.25), ReasonCode.FALL_TILT, caplog)


def test_fall_height_from_mocap(caplog: pytest.LogCaptureFixture) -> None:
    assert supervisor().check(healthy(mocap_pos=(0.0, 0.0, 0.081))) is None
    assert_trips(supervisor(), healthy(mocap_pos=(0.0, 0.0, 0.07)), ReasonCode.FALL_HEIGHT, caplog)


def test_roll_limit(caplog: pytest.LogCaptureFixture) -> None:
    # Roll limit below the fall limit, so it is the one that speaks.
    sup = supervisor(roll_limit_rad=0.3, fall_roll_rad=0.6)
    assert sup.check(healthy(roll=0.29)) is None
    assert_trips(sup, healthy(roll=-0.31), ReasonCode.ROLL_LIMIT, caplog)


def test_joint_limit_measured(caplog: pytest.LogCaptureFixture) -> None:
    q = np.full(8, 2.0)
    q[3] = LEGS.joint_max_rad + SAFETY.joint_margin_rad - 0.01
    assert supervisor().check(healthy(motor_q=q)) is None
    q[3] = LEGS.joint_min_rad - SAFETY.joint_margin_rad - 0.01
    assert_trips(supervisor(), healthy(motor_q=q), ReasonCode.JOINT_LIMIT, caplog)
    assert supervisor().check(healthy(motor_q=q, motor_fresh=(True, True, True, False, *(True,) * 4))) is None


def test_command_limit() -> None:
    sup = supervisor()
    q = np.full(8, 2.0)
    assert sup.check_commands(q, 0.0) is None
    q[5] = LEGS.joint_max_rad + 0.01
    event = sup.check_commands(q, 0.02)
    assert event is not None and event.reason is ReasonCode.COMMAND_LIMIT and event.motor == 5
    q[5] = np.nan
    assert sup.check_commands(q, 0.04) is not None


def test_command_rate() -> None:
    sup = supervisor(max_command_rate_rad_s=10.0)
    q = np.full(8, 2.0)
    assert sup.check_commands(q, 0.0) is None
    assert sup.check_commands(q + 0.19, 0.02) is None  # 9.5 rad/s
    event = sup.check_commands(q + 0.19 + 0.21, 0.04)  # 10.5 rad/s
    assert event is not None and event.reason is ReasonCode.COMMAND_RATE
    assert event.threshold == 10.0


def test_motor_fault(caplog: pytest.LogCaptureFixture) -> None:
    assert_trips(supervisor(), healthy(motor_fault=(0, 0, 2, 0, 0, 0, 0, 0)), ReasonCode.MOTOR_FAULT, caplog)
    assert supervisor().events == []


def test_motor_temperature(caplog: pytest.LogCaptureFixture) -> None:
    temps = np.full(8, 35.0)
    temps[7] = 79.0
    assert supervisor().check(healthy(motor_temperature=temps)) is None
    temps[7] = 81.0
    assert_trips(supervisor(), healthy(motor_temperature=temps), ReasonCode.MOTOR_TEMPERATURE, caplog)
    assert supervisor(motor_temperature_max_c=None).check(healthy(motor_temperature=temps)) is None


@pytest.mark.parametrize("reading", [np.nan, np.inf])
def test_a_motor_without_a_usable_temperature_trips(reading: float, caplog: pytest.LogCaptureFixture) -> None:
    """Issue 14.1: a NaN temperature (e.g. temperature_scale = nan) used to be skipped, so a hot motor never
    tripped. A motor that replied without a usable temperature now trips; one that did not reply is the CAN
    timeout's to judge, and with the check off nothing is read at all."""
    temps = np.full(8, 35.0)
    temps[5] = reading
    snap = healthy(motor_temperature=temps)
    assert_trips(supervisor(), snap, ReasonCode.MOTOR_TEMPERATURE, caplog)
    event = supervisor().check(snap)
    assert event is not None and event.motor == 5 and "no usable temperature" in event.message
    assert supervisor(motor_temperature_max_c=None).check(snap) is None
    if np.isnan(reading):  # never heard from: not a temperature trip (an inf held from a reply still is one)
        silent = healthy(motor_temperature=temps, motor_fresh=(*(True,) * 5, False, True, True))
        assert supervisor().check(silent) is None


def test_can_timeout_consecutive(caplog: pytest.LogCaptureFixture) -> None:
    sup = supervisor(can_timeout_cycles=3)
    missing = healthy(motor_fresh=(True, False, *(True,) * 6))
    assert sup.check(missing) is None
    assert sup.check(missing) is None
    assert sup.check(healthy()) is None  # a reply resets the streak
    assert sup.check(missing) is None and sup.check(missing) is None
    assert_trips(sup, missing, ReasonCode.CAN_TIMEOUT, caplog)


def test_imu_timeout(caplog: pytest.LogCaptureFixture) -> None:
    assert supervisor().check(healthy(imu_age_s=0.049)) is None
    assert_trips(supervisor(), healthy(imu_age_s=0.051), ReasonCode.IMU_TIMEOUT, caplog)
    assert_trips(supervisor(), healthy(imu_age_s=None), ReasonCode.IMU_TIMEOUT, caplog)


def test_mocap_stale(caplog: pytest.LogCaptureFixture) -> None:
    assert_trips(supervisor(), healthy(mocap_age_s=0.2), ReasonCode.MOCAP_STALE, caplog)
    assert_trips(supervisor(), healthy(mocap_pos=None, mocap_age_s=None), ReasonCode.MOCAP_STALE, caplog)
    no_mocap = Supervisor(SAFETY, LEGS, mocap_required=False)
    assert no_mocap.check(healthy(mocap_pos=None, mocap_age_s=None)) is None


def test_mocap_untracked_streak(caplog: pytest.LogCaptureFixture) -> None:
    sup = supervisor(mocap_untracked_steps=3)
    lost = healthy(mocap_tracked=False)
    assert sup.check(lost) is None and sup.check(lost) is None
    assert_trips(sup, lost, ReasonCode.MOCAP_UNTRACKED, caplog)


def test_workspace(caplog: pytest.LogCaptureFixture) -> None:
    assert supervisor().check(healthy(mocap_pos=(3.9, 1.4, 0.18))) is None
    assert_trips(supervisor(), healthy(mocap_pos=(4.1, 0.0, 0.18)), ReasonCode.WORKSPACE, caplog)
    assert_trips(supervisor(), healthy(mocap_pos=(0.0, -1.6, 0.18)), ReasonCode.WORKSPACE, caplog)


def test_overrun_streak(caplog: pytest.LogCaptureFixture) -> None:
    sup = supervisor(overrun_streak=2)
    assert sup.check(healthy(overrun=True)) is None
    assert sup.check(healthy()) is None
    assert sup.check(healthy(overrun=True)) is None
    assert_trips(sup, healthy(overrun=True), ReasonCode.OVERRUN_STREAK, caplog)


def test_link_loss(caplog: pytest.LogCaptureFixture) -> None:
    assert supervisor().check(healthy(link_silent_s=None)) is None  # no link (single process)
    assert supervisor().check(healthy(link_silent_s=1.9)) is None
    assert_trips(supervisor(), healthy(link_silent_s=2.5), ReasonCode.LINK_LOSS, caplog)


def test_operator_stop_first(caplog: pytest.LogCaptureFixture) -> None:
    # The operator's stop wins over everything else in the same cycle.
    assert_trips(supervisor(), healthy(operator_stop="key", roll=1.0), ReasonCode.OPERATOR_STOP, caplog)


def test_non_finite(caplog: pytest.LogCaptureFixture) -> None:
    assert_trips(supervisor(), healthy(roll=float("nan")), ReasonCode.NON_FINITE, caplog)


def test_disabled_reason_is_skipped() -> None:
    sup = Supervisor(SAFETY, LEGS, disabled=frozenset({ReasonCode.WORKSPACE}))
    assert sup.check(healthy(mocap_pos=(9.0, 0.0, 0.18))) is None


def test_terminal_classification() -> None:
    assert ReasonCode.FALL_TILT.terminal and ReasonCode.FALL_HEIGHT.terminal
    assert not ReasonCode.OPERATOR_STOP.terminal and not ReasonCode.TIME_LIMIT.terminal
    assert not ReasonCode.TIME_LIMIT.is_trip
