"""SafeStop against the drivers' device models (the light rig, lockstep): damping with kp = 0, kd > 0 for the set time, then a
disable confirmed by the replies; retries and an honest report when a motor or the bus is gone."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from minitaur_hil.can.devices import FrameEvent
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from minitaur_hil.config import SafeStopConfig
from minitaur_hil.control.clock import LoopClock
from minitaur_hil.control.devices import RobotIO, rig_clock, rig_io
from minitaur_hil.control.safestop import SafeStop
from minitaur_hil.safety.reasons import ReasonCode

PERIOD = 0.02


@pytest.fixture
def rig() -> Iterator[tuple[StandRig, RobotIO]]:
    stand = StandRig(RigSettings(step_s=PERIOD, threaded=False, pose=2.0))
    io = rig_io(stand)
    yield stand, io
    io.close()
    stand.close()


def enabled_rig(rig: tuple[StandRig, RobotIO]) -> tuple[StandRig, RobotIO]:
    stand, io = rig
    io.motors.enable()
    io.motors.cycle(np.full(8, 2.0), 2.58, 0.03)
    assert all(m.enabled for m in stand.motors)
    return stand, io


def test_damps_for_the_set_time_then_disables(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    gains: list[tuple[float, float, bool]] = []

    def watch(event: FrameEvent) -> None:
        if event.full_set:
            c = stand.motors[0].command
            gains.append((c.kp, c.kd, c.enabled))

    stand.host.on_after_frame(watch)
    stop = SafeStop(io.motors, SafeStopConfig(damping_kd=0.4, damping_s=0.5), rig_clock(stand), PERIOD)
    t0 = stand.now()
    report = stop.run(ReasonCode.FALL_TILT, "test")
    assert report.confirmed and report.damping_cycles == 25 and report.attempts == 1
    damping = [g for g in gains if g[2]][:25]
    assert len(damping) == 25 and all(kp == 0.0 and abs(kd - 0.4) < 0.01 for kp, kd, _ in damping)
    assert stand.now() - t0 >= 0.5  # 0.5 s of (sim) time damped before the disable
    assert not stand.any_enabled()
    assert stop.last_report is report and report.to_message()["confirmed"] is True


def test_silent_motor_is_retried_and_reported(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    stand.motors[3].faults.silent = True
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.1, disable_attempts=2), rig_clock(stand), PERIOD)
    report = stop.run(ReasonCode.CAN_TIMEOUT)
    assert not report.confirmed and report.attempts == 2
    assert report.disabled == (True, True, True, False, True, True, True, True)
    assert not stand.any_enabled()  # the exit frame still reached the silent motor


def test_dead_bus_does_not_raise(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    stand.bus.shutdown()  # the devices are gone: nobody answers any more
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.1), rig_clock(stand), PERIOD)
    report = stop.run(ReasonCode.EXCEPTION, "bus gone")
    assert not report.confirmed and not any(report.disabled)


def test_armed_runs_on_an_exception(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.1), rig_clock(stand), PERIOD)
    with pytest.raises(ZeroDivisionError), stop.armed():
        _ = 1 / 0
    assert stop.last_report is not None and stop.last_report.reason is ReasonCode.EXCEPTION
    assert "ZeroDivisionError" in stop.last_report.detail
    assert not stand.any_enabled()


def test_armed_runs_when_left_without_a_stop(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.0), rig_clock(stand), PERIOD)
    with stop.armed():
        pass
    assert stop.last_report is not None and stop.last_report.damping_cycles == 0
    assert not stand.any_enabled()
    with stop.armed():
        stop.run(ReasonCode.TIME_LIMIT)
    assert len(stop.reports) == 2  # an explicit stop is not repeated on exit


class _FailingClock:
    """A loop clock whose ``wait_next`` raises ``exc`` from its ``after``-th tick on (0: at once)."""

    realtime = False
    missed = 0

    def __init__(self, inner: LoopClock, exc: BaseException, after: int) -> None:
        self.inner = inner
        self.exc = exc
        self.after = after
        self.ticks = 0

    def start(self, period_s: float) -> float:
        return self.inner.start(period_s)

    def wait_next(self) -> tuple[float, float]:
        if self.ticks >= self.after:
            raise self.exc
        self.ticks += 1
        return self.inner.wait_next()

    def now(self) -> float:
        return self.inner.now()

    def monotonic(self) -> float:
        return self.inner.monotonic()


@pytest.mark.parametrize("after", [0, 3])
def test_a_raising_clock_still_ends_in_a_confirmed_disable(rig: tuple[StandRig, RobotIO], after: int) -> None:
    """Issue 14.3: an exception from the clock while damping used to skip the disable (and, inside
    ``armed()``, the pending flag was already cleared, so nothing else disabled either)."""
    stand, io = enabled_rig(rig)
    clock = _FailingClock(rig_clock(stand), RuntimeError("clock source gone"), after)
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.5), clock, PERIOD)
    report = stop.run(ReasonCode.FALL_TILT, "test")
    assert report.confirmed and not stand.any_enabled()
    assert report.damping_cycles == after
    assert any("RuntimeError: clock source gone" in e for e in report.errors), report.errors
    assert stop.last_report is report


def test_a_raising_clock_inside_armed_disables_once_and_lets_the_error_through(
    rig: tuple[StandRig, RobotIO],
) -> None:
    stand, io = enabled_rig(rig)
    clock = _FailingClock(rig_clock(stand), SystemExit(4), 2)
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.5), clock, PERIOD)
    with pytest.raises(SystemExit), stop.armed():
        stop.run(ReasonCode.TIME_LIMIT)
    assert not stand.any_enabled()
    assert len(stop.reports) == 1 and stop.reports[0].confirmed
    assert stop.reports[0].damping_cycles == 2 and "SystemExit" in stop.reports[0].errors[0]


def test_a_disable_that_raises_system_exit_still_makes_every_attempt(rig: tuple[StandRig, RobotIO]) -> None:
    stand, io = enabled_rig(rig)
    real_disable = io.motors.disable
    calls = [0]

    def disable() -> tuple[bool, ...]:
        calls[0] += 1
        if calls[0] == 1:
            raise SystemExit(1)
        return tuple(real_disable())

    io.motors.disable = disable  # type: ignore[method-assign]
    stop = SafeStop(io.motors, SafeStopConfig(damping_s=0.0, disable_attempts=3), rig_clock(stand), PERIOD)
    with pytest.raises(SystemExit):
        stop.run(ReasonCode.EXCEPTION)
    assert calls[0] == 2 and not stand.any_enabled()
    assert stop.last_report is not None and stop.last_report.confirmed
