"""Motor calibration against the drivers' device models on a virtual bus (the light rig, can.stand_rig).

The rig hides per-motor encoder offsets and mounting directions; calibration must recover the offsets within
0.01 rad, detect a flipped direction, refuse noisy, moving, out-of-range, faulted or silent motors, and leave
every motor disabled.
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Iterator, Sequence

import pytest

from minitaur_hil.calibration.apply import apply_to_motor_configs, raw_motor_configs
from minitaur_hil.calibration.direction_check import RigObserver
from minitaur_hil.calibration.model import Calibration, default_calibration
from minitaur_hil.calibration.motors import (
    DirectionCheckSettings,
    ReadingLimits,
    calibrate_motors,
)
from minitaur_hil.calibration.refusal import CalibrationRefusedError
from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig

FAST_CHECK = DirectionCheckSettings(duration_s=0.2, settle_s=0.1, rate_hz=200.0)
LIMITS = ReadingLimits(samples=30, rate_hz=200.0)
BASE = default_calibration()


@pytest.fixture
def rig() -> Iterator[StandRig]:
    with StandRig() as bench:
        for motor in BASE.motors:
            bench.set_joint(motor.name, direction=motor.direction)
        bench.pose(math.pi / 2)
        yield bench


def _bus(rig: StandRig, names: Sequence[str] | None = None) -> MotorBus:
    configs = raw_motor_configs(apply_to_motor_configs(BASE, default_motor_configs()))
    if names is not None:
        configs = [c for c in configs if c.name in names]
    return MotorBus(open_bus(rig.spec), configs, reply_timeout_s=0.05, owns_bus=True)


def _reasons(error: CalibrationRefusedError) -> set[tuple[str, str]]:
    return {(p.motor, p.reason) for p in error.problems}


def _yes(_message: str) -> bool:
    return True


def test_offsets_are_recovered_within_10_mrad(rig: StandRig) -> None:
    rng = random.Random(4)
    hidden = {m.name: rng.uniform(-2.0, 2.0) for m in BASE.motors}
    for name, offset in hidden.items():
        rig.set_joint(name, encoder_offset=offset, noise_std=0.0005)
    with _bus(rig) as bus:
        result = calibrate_motors(bus, BASE, limits=LIMITS)
    for motor in result.calibration.motors:
        assert motor.offset == pytest.approx(hidden[motor.name], abs=0.01)
        assert motor.direction == BASE.motor(motor.name).direction
        assert not motor.direction_verified
    assert result.calibration.provenance.motors.method == "reference-pose"
    assert result.calibration.provenance.imu == BASE.provenance.imu
    assert not any(rig.enabled().values())


def test_a_non_default_reference_pose_is_honoured(rig: StandRig) -> None:
    pose = {m.name: 1.2 + 0.05 * i for i, m in enumerate(BASE.motors)}
    rig.pose(pose)
    rig.set_joint("FR-R", encoder_offset=0.7)
    with _bus(rig) as bus:
        cal = calibrate_motors(bus, BASE, pose=pose, limits=LIMITS).calibration
    assert cal.motor("FR-R").offset == pytest.approx(0.7, abs=0.01)
    assert cal.motor("BL-L").offset == pytest.approx(0.0, abs=0.01)
    assert "1.3000" in cal.provenance.motors.notes


def test_direction_check_detects_a_flipped_motor_and_recovers_its_offset(rig: StandRig) -> None:
    rig.set_joint("BR-L", direction=-1, encoder_offset=0.45)  # base says +1
    rig.set_joint("FL-R", encoder_offset=-0.3)
    observer = RigObserver(rig)
    questions: list[str] = []

    def confirm(message: str) -> bool:
        questions.append(message)
        return True

    with _bus(rig) as bus:
        result = calibrate_motors(
            bus, BASE, limits=LIMITS, direction_check=FAST_CHECK, observer=observer, confirm_motion=confirm
        )
    cal = result.calibration
    assert result.flipped() == ["BR-L"]
    assert cal.motor("BR-L").direction == -1
    assert cal.motor("BR-L").offset == pytest.approx(0.45, abs=0.01)
    assert cal.motor("FL-R").offset == pytest.approx(-0.3, abs=0.01)
    assert all(m.direction_verified for m in cal.motors)
    assert cal.provenance.motors.method == "reference-pose+direction-check"
    assert "BR-L" in cal.provenance.motors.notes
    # Each motor followed the step in its own frame; the operator was asked once, before any motion.
    assert all(abs(r.followed_raw) > 0.05 for r in result.directions.values())
    assert len(questions) == 1 and "hands clear" in questions[0]
    assert len(observer.log) == 8 and "tip DOWN" in observer.log[0]
    assert not any(rig.enabled().values())
    # The joints are back where the operator left them.
    assert rig.joint_angle("BR-L") == pytest.approx(math.pi / 2, abs=0.02)


def test_a_leg_that_can_only_close_is_checked_the_other_way(rig: StandRig) -> None:
    # Toes on the ground: no joint opens beyond the pose. FL-L is flipped, so its "open" step is "close".
    for motor in BASE.motors:
        rig.set_joint(motor.name, stop_above=math.pi / 2 + 0.005)
    rig.set_joint("FL-L", direction=1)
    observer = RigObserver(rig)
    with _bus(rig, ["FL-L", "FL-R"]) as bus:
        result = calibrate_motors(
            bus, BASE, limits=LIMITS, direction_check=FAST_CHECK, observer=observer, confirm_motion=_yes
        )
    assert result.flipped() == ["FL-L"]
    # FL-R (not flipped) opened into its stop first, then closed; FL-L's first attempt already closed it.
    assert result.directions["FL-R"].commanded_raw == pytest.approx(-BASE.motor("FL-R").direction * 0.1)
    assert result.directions["FL-L"].commanded_raw == pytest.approx(BASE.motor("FL-L").direction * 0.1)
    assert sum("tip UP" in line for line in observer.log) == 1


def test_calibration_applied_to_the_bus_reads_true_joint_angles(rig: StandRig) -> None:
    rig.set_joint("FL-L", encoder_offset=1.1)
    rig.set_joint("FR-L", direction=-1, encoder_offset=-0.8)
    with _bus(rig) as bus:
        cal = calibrate_motors(
            bus,
            BASE,
            limits=LIMITS,
            direction_check=FAST_CHECK,
            observer=RigObserver(rig),
            confirm_motion=_yes,
        ).calibration
    rig.pose({"FL-L": 2.0, "FR-L": 1.1})
    configs = apply_to_motor_configs(cal, default_motor_configs())
    with MotorBus(open_bus(rig.spec), configs, reply_timeout_s=0.05, owns_bus=True) as bus:
        states = {s.name: s for s in bus.cycle([MotorCommand.limp()] * len(configs))}
    assert states["FL-L"].q == pytest.approx(2.0, abs=0.01)
    assert states["FR-L"].q == pytest.approx(1.1, abs=0.01)


def test_declined_motion_skips_the_direction_check(rig: StandRig) -> None:
    with _bus(rig) as bus:
        result = calibrate_motors(
            bus,
            BASE,
            limits=LIMITS,
            direction_check=FAST_CHECK,
            observer=RigObserver(rig),
            confirm_motion=lambda _m: False,
        )
        assert bus.stats.sent > 0
    assert result.directions == {}
    assert not any(m.direction_verified for m in result.calibration.motors)
    assert not any(m.enabled for m in rig.motors)
    assert all(m.counters.specials == 0 for m in rig.motors)  # never enabled


def test_refuses_noisy_readings(rig: StandRig) -> None:
    rig.set_joint("BL-R", noise_std=0.01)
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(bus, BASE, limits=LIMITS)
    assert ("BL-R", "noisy") in _reasons(info.value)
    assert {p.motor for p in info.value.problems} == {"BL-R"}


def test_refuses_a_leg_that_is_being_moved(rig: StandRig) -> None:
    rig.set_joint("FR-R", hand_rate=0.3)
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(bus, BASE, limits=LIMITS)
    assert ("FR-R", "moving") in _reasons(info.value)


def test_refuses_a_reading_near_the_wrap_edge(rig: StandRig) -> None:
    rig.set_joint("FR-L", encoder_offset=10.6)  # reads pi/2 + 10.6 = 12.17 rad of a +-12.5 range
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(bus, BASE, limits=LIMITS)
    assert _reasons(info.value) == {("FR-L", "out-of-range")}
    assert "firmware zero" in str(info.value)


def test_refuses_a_motor_reporting_a_fault(rig: StandRig) -> None:
    rig.motor("BR-R").faults.fault_code = 1
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(bus, BASE, limits=LIMITS)
    assert ("BR-R", "fault") in _reasons(info.value)
    assert "over-temperature" in str(info.value)


def test_refuses_a_silent_motor(rig: StandRig) -> None:
    rig.motor("FL-R").faults.silent = True
    with _bus(rig) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(bus, BASE, limits=LIMITS)
    assert _reasons(info.value) == {("FL-R", "no-reply")}


def test_refuses_a_jammed_leg_in_the_direction_check(rig: StandRig) -> None:
    rig.set_joint("FL-R", blocked=True)
    with _bus(rig, ["FL-L", "FL-R"]) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(
            bus,
            BASE,
            limits=LIMITS,
            direction_check=FAST_CHECK,
            observer=RigObserver(rig),
            confirm_motion=_yes,
        )
    assert _reasons(info.value) == {("FL-R", "did-not-follow")}
    assert not any(rig.enabled().values())


class _BlindObserver:
    """An operator who did not see the leg move (answers 'don't know')."""

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        del motor, expectation, step_rad

    def after(self, motor: str) -> int:
        del motor
        return 0


def test_refuses_when_the_motion_is_not_observed(rig: StandRig) -> None:
    with _bus(rig, ["BL-L"]) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(
            bus,
            BASE,
            limits=LIMITS,
            direction_check=FAST_CHECK,
            observer=_BlindObserver(),
            confirm_motion=_yes,
        )
    assert _reasons(info.value) == {("BL-L", "direction-not-observed")}
    assert not any(rig.enabled().values())


class _FaultInjectingObserver(RigObserver):
    """Watches the rig and makes a motor fault as soon as its motion starts."""

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        super().before(motor, expectation, step_rad)
        self.rig.motor(motor).faults.fault_code = 2


def test_a_fault_during_the_motion_stops_it_and_disables(rig: StandRig) -> None:
    with _bus(rig, ["FR-L", "FR-R"]) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(
            bus,
            BASE,
            limits=LIMITS,
            direction_check=FAST_CHECK,
            observer=_FaultInjectingObserver(rig),
            confirm_motion=_yes,
        )
    assert _reasons(info.value) == {("FR-L", "aborted")}
    assert "over-current" in str(info.value)
    assert not any(rig.enabled().values())


def test_subset_calibration_keeps_the_other_motors(rig: StandRig) -> None:
    rig.set_joint("BR-R", encoder_offset=0.2)
    with _bus(rig, ["BR-R"]) as bus:
        cal: Calibration = calibrate_motors(bus, BASE, limits=LIMITS).calibration
    assert cal.motor_names() == BASE.motor_names()
    assert cal.motor("BR-R").offset == pytest.approx(0.2, abs=0.01)
    assert cal.motor("FL-L") == BASE.motor("FL-L")


def test_large_offset_change_against_a_measured_calibration_is_flagged(rig: StandRig) -> None:
    with _bus(rig) as bus:
        first = calibrate_motors(bus, BASE, limits=LIMITS)
        assert first.warnings == []  # the shipped file is not a measurement: nothing to compare with
        rig.set_joint("BL-R", encoder_offset=0.8)  # as if the motor had been swapped
        second = calibrate_motors(bus, first.calibration, limits=LIMITS)
    assert len(second.warnings) == 1 and second.warnings[0].startswith("BL-R: offset moved +0.8")
    assert second.calibration.motor("BL-R").offset == pytest.approx(0.8, abs=0.01)


def test_direction_check_settings_are_bounded() -> None:
    with pytest.raises(ValueError, match="step_rad"):
        DirectionCheckSettings(step_rad=0.5)
    with pytest.raises(ValueError, match="step_rad"):
        DirectionCheckSettings(step_rad=-0.001)
    with pytest.raises(ValueError, match="kp"):
        DirectionCheckSettings(kp=50.0)
    with pytest.raises(ValueError, match="duration_s"):
        DirectionCheckSettings(duration_s=0.05)


# -- issue 25: the motors are held while the operator is asked --------------------------------------------


class _SlowOperator(RigObserver):
    """Watches the rig like an operator who takes ``think_s`` to answer each question."""

    def __init__(self, rig: StandRig, think_s: float) -> None:
        super().__init__(rig)
        self.think_s = think_s
        self.cycles_while_asked: list[int] = []

    def after(self, motor: str) -> int:
        before = self.rig.motor(motor).counters.commands
        threading.Event().wait(self.think_s)  # the operator looks, then answers
        self.cycles_while_asked.append(self.rig.motor(motor).counters.commands - before)
        return super().after(motor)


#: The rig's firmware watchdog in the hold test: the STM32's 25 ms stretched so that a shared machine's
#: scheduling stalls (seen up to 90 ms at a load of 3 on 2 cores) cannot trip it, while every question (0.3 s)
#: still outlasts it twice over when nothing is sent.
HOLD_TEST_WATCHDOG_S = 0.15


def test_motors_stay_held_while_the_operator_answers() -> None:
    """No motor goes limp on its firmware watchdog while a direction question is open: the bus is cycled
    throughout each question, so the held leg does not sag and the return ramp starts from the set-point."""
    with StandRig(RigSettings(motor_timeout_s=HOLD_TEST_WATCHDOG_S)) as rig:
        for motor in BASE.motors:
            rig.set_joint(motor.name, direction=motor.direction)
        rig.set_joint("BR-L", direction=-1)  # base says +1
        rig.pose(math.pi / 2)
        operator = _SlowOperator(rig, think_s=2 * HOLD_TEST_WATCHDOG_S)
        with _bus(rig) as bus:
            result = calibrate_motors(
                bus, BASE, limits=LIMITS, direction_check=FAST_CHECK, observer=operator, confirm_motion=_yes
            )
        trips = {m.config.name: m.counters.watchdog_trips for m in rig.motors}
        assert trips == dict.fromkeys(BASE.motor_names(), 0)
        assert result.flipped() == ["BR-L"]
        assert len(operator.cycles_while_asked) == 8 and min(operator.cycles_while_asked) > 0
        assert not any(rig.enabled().values())


class _FaultWhileAsked(RigObserver):
    """The motor faults while the operator is still deciding what they saw."""

    disabled_while_asked = False

    def after(self, motor: str) -> int:
        self.rig.motor(motor).faults.fault_code = 2
        pause = threading.Event()
        # The hold sees the fault and disables at once, not after the answer: wait up to 2 s for it.
        for _ in range(200):
            if not any(self.rig.enabled().values()):
                break
            pause.wait(0.01)
        self.disabled_while_asked = not any(self.rig.enabled().values())
        return super().after(motor)


def test_a_fault_while_the_operator_is_asked_disables_at_once(rig: StandRig) -> None:
    operator = _FaultWhileAsked(rig)
    with _bus(rig, ["FR-L", "FR-R"]) as bus, pytest.raises(CalibrationRefusedError) as info:
        calibrate_motors(
            bus, BASE, limits=LIMITS, direction_check=FAST_CHECK, observer=operator, confirm_motion=_yes
        )
    assert operator.disabled_while_asked
    assert _reasons(info.value) == {("FR-L", "aborted")}
    assert "over-current" in str(info.value)
    assert not any(rig.enabled().values())
