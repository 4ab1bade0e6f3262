"""The direction check: a small, slow, low-gain commanded motion of one motor at a time, and an observer.

The direction in a calibration decides which way a motor turns for a positive joint step; only someone (or
something) watching the joint can tell whether that is right. ``check_directions`` enables the motors, holds
them at low gain, moves each by a small step and back, and asks the ``MotionObserver`` what it saw. A leg
that cannot move one way (toes on the ground) is tried the other way. Motors are disabled on every exit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

from minitaur_hil.calibration.refusal import CalibrationRefusedError, Problem
from minitaur_hil.can.motor_bus import MotorBus, MotorBusError, MotorCommand, MotorState


class MotionObserver(Protocol):
    """Whoever watches the joint during the direction check: the operator, or an emulator's ground truth."""

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        """Called with the motion about to happen: described for a person, and as a joint-angle step."""

    def after(self, motor: str) -> int:
        """+1: the joint moved as described (by about ``step_rad``); -1: the opposite way; 0: no motion seen."""
        ...


class _SeesJoints(Protocol):
    def joint_angle(self, name: str) -> float: ...


class RigObserver:
    """An observer that reads the true joint angles of a rig (``can.stand_rig.StandRig``): no operator needed."""

    def __init__(self, rig: _SeesJoints, min_fraction: float = 0.3) -> None:
        self.rig = rig
        self.min_fraction = min_fraction
        self._before: dict[str, tuple[float, float]] = {}
        self.log: list[str] = []

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        self._before[motor] = (self.rig.joint_angle(motor), step_rad)
        self.log.append(expectation)

    def after(self, motor: str) -> int:
        start, step = self._before.pop(motor)
        return observed_sign(self.rig.joint_angle(motor) - start, step, self.min_fraction)


def observed_sign(moved: float, step_rad: float, min_fraction: float = 0.3) -> int:
    """+1 when a joint moved with the step, -1 against it, 0 when it moved less than ``min_fraction`` of it."""
    if abs(moved) < min_fraction * abs(step_rad):
        return 0
    return 1 if moved * step_rad > 0 else -1


@dataclass(frozen=True)
class DirectionCheckSettings:
    """The small, slow, low-gain motion of the direction check."""

    step_rad: float = 0.1
    duration_s: float = 1.0
    settle_s: float = 0.3
    kp: float = 2.0  # N·m/rad: 0.2 N·m at the full step, less than a finger's push
    kd: float = 0.05  # N·m·s/rad
    rate_hz: float = 100.0
    #: The motor must reach this fraction of the commanded step in its own frame.
    min_follow: float = 0.5
    #: Consecutive cycles without a reply from one motor that stop the motion.
    max_missed_cycles: int = 3

    def __post_init__(self) -> None:
        # Negative steps close the leg (toe up): the choice when the toes rest on the ground.
        if not 0.01 <= abs(self.step_rad) <= 0.3:
            raise ValueError(f"|step_rad| must be in [0.01, 0.3] rad (got {self.step_rad})")
        if not 0.0 < self.kp <= 10.0:
            raise ValueError(f"kp must be in (0, 10] N·m/rad for a direction check (got {self.kp})")
        if self.duration_s < 0.2:
            raise ValueError(f"duration_s must be at least 0.2 s for a slow motion (got {self.duration_s})")


@dataclass(frozen=True)
class DirectionResult:
    name: str
    assumed: int
    direction: int
    commanded_raw: float
    followed_raw: float
    observed: int


def describe_motion(name: str, step_rad: float) -> str:
    """What the operator should see when joint ``name`` moves by ``step_rad`` (FORMAT.md angle sense)."""
    way = "DOWN" if step_rad > 0 else "UP"
    toward = "toward the toe" if step_rad > 0 else "away from the toe"
    return (
        f"{name}: its upper link should tip {way} by about {math.degrees(abs(step_rad)):.0f}° "
        f"(from horizontal {toward}), then come back"
    )


def _move(
    bus: MotorBus,
    hold: list[float],
    index: int,
    start: float,
    end: float,
    settings: DirectionCheckSettings,
    duration_s: float,
    sleep: Callable[[float], None],
) -> list[MotorState]:
    """Ramp motor ``index`` from ``start`` to ``end`` (raw) on a cosine profile while the others hold."""
    period = 1.0 / settings.rate_hz
    steps = max(1, round(duration_s * settings.rate_hz))
    states: list[MotorState] = []
    missed = dict.fromkeys(bus.names, 0)
    for k in range(1, steps + 1):
        blend = 0.5 - 0.5 * math.cos(math.pi * min(1.0, k / steps))
        targets = list(hold)
        targets[index] = start + (end - start) * blend
        states = bus.cycle([MotorCommand.hold(q, settings.kp, settings.kd) for q in targets])
        for s in states:
            missed[s.name] = 0 if s.fresh else missed[s.name] + 1
        # One late reply is bus jitter; a fault or a motor that stays silent stops the motion.
        bad = [s for s in states if s.fault or missed[s.name] >= settings.max_missed_cycles]
        if bad:
            reasons = ", ".join(f"{s.name} ({s.fault_name if s.fault else 'no reply'})" for s in bad)
            raise CalibrationRefusedError(
                "direction check", [Problem(bus.names[index], "aborted", f"stopped the motion: {reasons}")]
            )
        sleep(period)
    return states


def _step_and_back(
    bus: MotorBus,
    hold: list[float],
    index: int,
    commanded: float,
    step: float,
    observer: MotionObserver,
    settings: DirectionCheckSettings,
    sleep: Callable[[float], None],
) -> tuple[float, float, bool, int]:
    """Move motor ``index`` by ``commanded`` (raw), ask the observer, move back.

    :returns: (commanded, followed, whether it followed, what the observer saw).
    """
    name = bus.names[index]
    observer.before(name, describe_motion(name, step), step)
    start = hold[index]
    _move(bus, hold, index, start, start + commanded, settings, settings.duration_s, sleep)
    states = _move(bus, hold, index, start + commanded, start + commanded, settings, settings.settle_s, sleep)
    followed = states[index].q_motor - start
    observed = observer.after(name)
    _move(bus, hold, index, start + commanded, start, settings, settings.duration_s, sleep)
    _move(bus, hold, index, start, start, settings, settings.settle_s, sleep)
    ok = followed * commanded > 0 and abs(followed) >= settings.min_follow * abs(commanded)
    return commanded, followed, ok, observed


def check_directions(
    bus: MotorBus,
    assumed: Mapping[str, int],
    observer: MotionObserver,
    settings: DirectionCheckSettings,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, DirectionResult]:
    """Move each motor by ``settings.step_rad`` (joint side) and back (then the other way if it could not
    move); return the directions found.

    :raises CalibrationRefusedError: when a motor does not follow, a joint's motion is not observed, or a motor
        faults or stops answering (the motors are disabled before it propagates).
    """
    results: dict[str, DirectionResult] = {}
    problems: list[Problem] = []
    try:
        bus.enable()
        hold = [s.q_motor for s in bus.states()]
        for index, name in enumerate(bus.names):
            # A leg resting on something (toes on the ground) moves only one way: try the other way too.
            attempts = []
            for step in (settings.step_rad, -settings.step_rad):
                attempt = _step_and_back(
                    bus, hold, index, assumed[name] * step, step, observer, settings, sleep
                )
                attempts.append(attempt)
                if attempt[2]:
                    break
            commanded, followed, ok, observed = attempts[-1]
            if not ok:
                moves = "; ".join(f"commanded {c:+.3f} rad, moved {f:+.3f} rad" for c, f, _, _ in attempts)
                problems.append(
                    Problem(
                        name,
                        "did-not-follow",
                        f"{moves} in its own frame at kp {settings.kp} N·m/rad: leg blocked, or wrong range set",
                    )
                )
                continue
            if observed == 0:
                problems.append(Problem(name, "direction-not-observed", "no motion of the joint was seen"))
                continue
            results[name] = DirectionResult(
                name, assumed[name], assumed[name] * observed, commanded, followed, observed
            )
    except MotorBusError as exc:
        problems.append(Problem("bus", "aborted", str(exc)))
    finally:
        unconfirmed = bus.disable(kd=settings.kd, damp_s=0.1)
        if unconfirmed:
            problems.append(
                Problem(", ".join(unconfirmed), "aborted", "did not confirm the disable: cut power")
            )
    if problems:
        raise CalibrationRefusedError("direction check", problems)
    return results
