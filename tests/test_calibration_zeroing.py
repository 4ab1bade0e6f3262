"""The safe firmware zero against the drivers' EmulatedMotor (STM32 profile: disabled only, flash-write
silence), on the light rig: preconditions, warnings, verification, and offsets shifted into the new frame."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from minitaur_hil.calibration.apply import apply_to_motor_configs
from minitaur_hil.calibration.model import default_calibration
from minitaur_hil.calibration.refusal import CalibrationRefusedError
from minitaur_hil.calibration.zeroing import ZERO_WARNINGS, ZeroSettings, safe_zero, shift_offsets_after_zero
from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig

BASE = default_calibration()
SETTINGS = ZeroSettings(timeout_s=1.5, polls=8, poll_rate_hz=100.0)


@pytest.fixture
def rig() -> Iterator[StandRig]:
    with StandRig(RigSettings(zero_silence_s=0.3)) as bench:
        for motor in BASE.motors:
            bench.set_joint(motor.name, direction=motor.direction, encoder_offset=0.25)
        bench.pose(1.3)
        yield bench


def _bus(rig: StandRig) -> MotorBus:
    configs = apply_to_motor_configs(BASE, default_motor_configs())
    return MotorBus(open_bus(rig.spec), configs, reply_timeout_s=0.05, owns_bus=True)


def _reasons(error: CalibrationRefusedError) -> set[tuple[str, str]]:
    return {(p.motor, p.reason) for p in error.problems}


def test_zero_is_confirmed_verified_and_offsets_follow(rig: StandRig) -> None:
    shown: list[str] = []

    def confirm(message: str) -> bool:
        shown.append(message)
        return True

    calibrated = BASE.model_copy(
        update={"motors": [m.model_copy(update={"offset": 0.25}) for m in BASE.motors]}
    )
    with _bus(rig) as bus:
        reports = safe_zero(bus, ["FL-L", "BR-R"], confirm=confirm, settings=SETTINGS)
        assert [r.name for r in reports] == ["FL-L", "BR-R"]
        assert all(r.verified and abs(r.after) <= SETTINGS.tolerance_rad for r in reports)
        # Raw before = direction * 1.3 + 0.25.
        assert reports[0].before == pytest.approx(-1.3 + 0.25, abs=0.002)
        assert reports[1].before == pytest.approx(1.3 + 0.25, abs=0.002)
        assert not bus.enabled
    # Every warning of the reference was shown, with the positions, before anything was sent.
    assert len(shown) == 1
    for warning in ZERO_WARNINGS:
        assert warning in shown[0]
    assert "FLASH" in shown[0] and "SILENT" in shown[0] and "FL-L -1.0500 rad" in shown[0]
    # Only the named motors were zeroed; the others kept their frame.
    assert rig.motor("FL-L").zero_offset == pytest.approx(-1.3, abs=0.002)
    assert rig.motor("FR-L").zero_offset == pytest.approx(-0.25)

    shifted = shift_offsets_after_zero(calibrated, reports)
    assert shifted.provenance.motors.method == "firmware-zero-shift"
    rig.pose({"FL-L": 0.9, "BR-R": 2.0, "FR-L": 1.0})
    configs = apply_to_motor_configs(shifted, default_motor_configs())
    with MotorBus(open_bus(rig.spec), configs, reply_timeout_s=0.05, owns_bus=True) as bus:
        states = {s.name: s for s in bus.cycle([MotorCommand.limp()] * len(configs))}
    for name, angle in {"FL-L": 0.9, "BR-R": 2.0, "FR-L": 1.0}.items():
        assert states[name].q == pytest.approx(angle, abs=0.01)


def test_refuses_while_enabled_and_sends_nothing(rig: StandRig) -> None:
    with _bus(rig) as bus:
        bus.enable()
        with pytest.raises(CalibrationRefusedError, match="disable them before") as info:
            safe_zero(bus, confirm=lambda _m: True, settings=SETTINGS)
        assert _reasons(info.value) == {("bus", "aborted")}
    assert all(m.zero_offset == pytest.approx(-0.25) for m in rig.motors)


def test_declining_sends_nothing(rig: StandRig) -> None:
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError, match="declined"):
        safe_zero(bus, confirm=lambda _m: False, settings=SETTINGS)
    assert all(m.counters.specials == 0 for m in rig.motors)


def test_refuses_a_moving_faulted_or_silent_motor(rig: StandRig) -> None:
    rig.set_joint("FL-R", hand_rate=0.5)
    rig.motor("BL-L").faults.fault_code = 5
    rig.motor("FR-R").faults.silent = True
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        safe_zero(bus, confirm=lambda _m: True, settings=SETTINGS)
    assert _reasons(info.value) == {("FL-R", "moving"), ("BL-L", "fault"), ("FR-R", "no-reply")}
    assert "encoder fault" in str(info.value)
    assert all(m.counters.specials == 0 for m in rig.motors)


def test_refuses_an_unknown_motor(rig: StandRig) -> None:
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError, match="no such motor"):
        safe_zero(bus, ["TAIL"], confirm=lambda _m: True, settings=SETTINGS)


def test_a_motor_that_stays_silent_fails_verification(rig: StandRig) -> None:
    def confirm_then_motor_dies(_message: str) -> bool:
        rig.motor("BR-L").faults.silent = True
        return True

    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        safe_zero(bus, ["BR-L"], confirm=confirm_then_motor_dies, settings=SETTINGS)
    assert _reasons(info.value) == {("bus", "aborted")}
    assert "BR-L" in str(info.value)


def test_reference_pose_zero_then_offsets_are_minus_direction_times_pose(rig: StandRig) -> None:
    rig.pose(math.pi / 2)
    with _bus(rig) as bus:
        reports = safe_zero(bus, confirm=lambda _m: True, settings=SETTINGS)
    shifted = shift_offsets_after_zero(BASE, reports)
    # BASE thought the offsets were 0 (they were 0.25): its frame error carries over unchanged.
    for motor in shifted.motors:
        expected = -BASE.motor(motor.name).direction * math.pi / 2 + 0.0 - 0.25
        assert motor.offset == pytest.approx(expected, abs=0.003)
