"""Motor calibration: offsets from the reference pose, then a direction check by a small commanded motion.

The procedure (``calibrate_motors``) runs on a ``MotorBus`` built on *raw* motor configs (direction +1,
offset 0, see ``apply.raw_motor_configs``), so commands and states are in each motor's own frame:

1. Motors stay disabled. The operator has put every leg in the reference pose (``calibration/FORMAT.md``).
   The bus sends zero-gain commands (kp = kd = τ = 0): the firmware answers every frame with its state and,
   disabled, applies no torque (STM32 firmware stores the limp command, harmless at the next enable).
2. Each motor is read ``samples`` times. Refusal when a motor does not answer, reports a fault, reads noisy or
   moving (a hand on a leg), or out of range (too close to the 16-bit wrap, or an offset outside its range).
3. ``offset = raw_at_reference - direction * q_reference`` per motor.
4. After the operator's confirmation: enable, hold every motor at its measured position at low gain, move one
   motor at a time by ``step_rad`` (joint side, with the assumed direction) over ``duration_s``, and ask an
   observer which way the joint moved; a joint that moved the other way has the opposite direction. The
   motor must also follow the command in its own frame, or the check refuses (blocked leg, wrong ranges).
   The motors are disabled on every exit path.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from minitaur_hil.calibration.direction_check import (
    DirectionCheckSettings,
    DirectionResult,
    MotionObserver,
    check_directions,
    describe_motion,
)
from minitaur_hil.calibration.model import (
    REFERENCE_POSE_RAD,
    Calibration,
    CalibrationError,
    MotorCalibration,
    provenance_now,
    with_motors,
)
from minitaur_hil.calibration.refusal import CalibrationRefusedError, Problem
from minitaur_hil.can.motor_bus import FAULT_NAMES, MotorBus, MotorCommand, MotorState

__all__ = [
    "DirectionCheckSettings",
    "DirectionResult",
    "MotionObserver",
    "MotorCalibrationResult",
    "MotorReading",
    "ReadingLimits",
    "calibrate_motors",
    "check_directions",
    "check_readings",
    "compute_offsets",
    "describe_motion",
    "read_reference",
]


@dataclass(frozen=True)
class ReadingLimits:
    """How the reference-pose readings are taken and when they are refused."""

    samples: int = 50
    rate_hz: float = 100.0
    #: Std (rad) above which a motor's readings are noisy (a hand on the leg, a loose encoder).
    max_std_rad: float = 0.002
    #: Peak-to-peak (rad) over the readings above which the leg moved while being read.
    max_peak_to_peak_rad: float = 0.01
    #: Reported speed (rad/s) above which the joint is moving.
    max_speed_rad_s: float = 0.2
    #: Fraction of polls that must be answered.
    min_answered: float = 0.9
    #: Readings closer than this (rad) to either end of the position range are out of range: the 16-bit
    #: position wraps there and a reading cannot be told from its wrapped twin.
    edge_margin_rad: float = 0.5


@dataclass(frozen=True)
class MotorReading:
    """Summary of one motor's readings at the reference pose (raw motor frame)."""

    name: str
    mean: float
    std: float
    peak_to_peak: float
    max_speed: float
    answered: int
    polls: int
    faults: tuple[int, ...]


def _limp_all(bus: MotorBus) -> list[MotorState]:
    return bus.cycle([MotorCommand.limp()] * len(bus.names))


def read_reference(
    bus: MotorBus, limits: ReadingLimits, sleep: Callable[[float], None] = time.sleep
) -> dict[str, MotorReading]:
    """Poll every motor with zero-gain commands (no torque) and summarise its raw positions."""
    if bus.enabled:
        raise CalibrationError("refusing to read the reference pose with motors enabled: disable them first")
    positions: dict[str, list[float]] = {n: [] for n in bus.names}
    speeds: dict[str, float] = dict.fromkeys(bus.names, 0.0)
    faults: dict[str, set[int]] = {n: set() for n in bus.names}
    period = 1.0 / limits.rate_hz
    for _ in range(limits.samples):
        for state in _limp_all(bus):
            if not state.fresh:
                continue
            positions[state.name].append(state.q_motor)
            speeds[state.name] = max(speeds[state.name], abs(state.qd))
            if state.fault:
                faults[state.name].add(state.fault)
        sleep(period)
    readings = {}
    for name, values in positions.items():
        readings[name] = MotorReading(
            name=name,
            mean=statistics.fmean(values) if values else math.nan,
            std=statistics.pstdev(values) if len(values) > 1 else 0.0,
            peak_to_peak=(max(values) - min(values)) if values else 0.0,
            max_speed=speeds[name],
            answered=len(values),
            polls=limits.samples,
            faults=tuple(sorted(faults[name])),
        )
    return readings


def check_readings(
    readings: Mapping[str, MotorReading], bus: MotorBus, limits: ReadingLimits
) -> list[Problem]:
    """Every reason to refuse these readings (empty: usable)."""
    problems = []
    for config in bus.configs:
        r = readings[config.name]
        low, high = config.ranges.p_min + limits.edge_margin_rad, config.ranges.p_max - limits.edge_margin_rad
        if r.answered < limits.min_answered * r.polls:
            problems.append(Problem(r.name, "no-reply", f"answered {r.answered} of {r.polls} polls"))
            continue
        if r.faults:
            names = ", ".join(f"{code} ({FAULT_NAMES.get(code, 'unknown')})" for code in r.faults)
            problems.append(Problem(r.name, "fault", f"motor reports error code {names}"))
        if r.std > limits.max_std_rad:
            problems.append(
                Problem(
                    r.name, "noisy", f"position std {r.std:.4f} rad > {limits.max_std_rad} rad; hands off"
                )
            )
        if r.peak_to_peak > limits.max_peak_to_peak_rad or r.max_speed > limits.max_speed_rad_s:
            problems.append(
                Problem(
                    r.name,
                    "moving",
                    f"moved {r.peak_to_peak:.4f} rad (speed up to {r.max_speed:.3f} rad/s) while being read",
                )
            )
        if not low <= r.mean <= high:
            problems.append(
                Problem(
                    r.name,
                    "out-of-range",
                    f"reads {r.mean:.4f} rad, outside [{low:.2f}, {high:.2f}] (range minus "
                    f"{limits.edge_margin_rad} rad margin): firmware zero it near the reference pose first",
                )
            )
    return problems


def compute_offsets(
    readings: Mapping[str, MotorReading], directions: Mapping[str, int], pose: Mapping[str, float]
) -> dict[str, float]:
    """``offset = raw - direction * q_reference`` per motor (rad)."""
    return {name: readings[name].mean - directions[name] * pose[name] for name in directions}


@dataclass(frozen=True)
class MotorCalibrationResult:
    calibration: Calibration
    readings: dict[str, MotorReading]
    directions: dict[str, DirectionResult] = field(default_factory=dict)
    #: Not reasons to refuse, but worth a look (an offset far from a measured starting calibration).
    warnings: list[str] = field(default_factory=list)

    def flipped(self) -> list[str]:
        """Motors whose direction the check found opposite to the assumed one."""
        return [r.name for r in self.directions.values() if r.direction != r.assumed]


def calibrate_motors(
    bus: MotorBus,
    base: Calibration,
    *,
    pose: Mapping[str, float] | None = None,
    limits: ReadingLimits | None = None,
    direction_check: DirectionCheckSettings | None = None,
    observer: MotionObserver | None = None,
    confirm_motion: Callable[[str], bool] = lambda _message: False,
    sleep: Callable[[float], None] = time.sleep,
) -> MotorCalibrationResult:
    """Calibrate every motor on ``bus`` (raw configs) against the reference pose.

    :param base: the calibration to start from: CAN IDs, range sets and the assumed directions.
    :param pose: joint angles (rad) of the reference pose; default π/2 for every joint.
    :param direction_check: run the direction check (needs ``observer``); None skips it.
    :param confirm_motion: asked before any motor is enabled; False skips the direction check.
    :raises CalibrationRefusedError: with every problem found, motor by motor.
    """
    limits = limits or ReadingLimits()
    pose = pose or dict.fromkeys(bus.names, REFERENCE_POSE_RAD)
    missing = [n for n in bus.names if n not in base.motor_names()]
    if missing:
        raise CalibrationError(f"the base calibration has no entry for motors {missing}")
    readings = read_reference(bus, limits, sleep)
    problems = check_readings(readings, bus, limits)
    if problems:
        raise CalibrationRefusedError("motor calibration", problems)

    assumed = {n: base.motor(n).direction for n in bus.names}
    directions: dict[str, DirectionResult] = {}
    if direction_check is not None and observer is not None:
        message = (
            f"All {len(bus.names)} motors will be enabled and held at kp {direction_check.kp} N·m/rad; then each "
            f"moves {math.degrees(abs(direction_check.step_rad)):.0f}° over {direction_check.duration_s:.1f} s and "
            "back. Robot on its stand, legs free, hands clear?"
        )
        if confirm_motion(message):
            directions = check_directions(bus, assumed, observer, direction_check)
    final = {n: directions[n].direction if n in directions else assumed[n] for n in bus.names}
    offsets = compute_offsets(readings, final, pose)

    entries: list[MotorCalibration] = []
    problems = []
    for entry in base.motors:  # the base's order; motors not on this bus keep their values
        name = entry.name
        if name not in offsets:
            entries.append(entry)
            continue
        ranges = base.ranges_for(name)
        if not ranges.p_min <= offsets[name] <= ranges.p_max:
            problems.append(
                Problem(name, "out-of-range", f"offset {offsets[name]:.4f} rad is outside the position range")
            )
            continue
        update = {"offset": offsets[name], "direction": final[name], "direction_verified": name in directions}
        entries.append(entry.model_copy(update=update))
    if problems:
        raise CalibrationRefusedError("motor calibration", problems)
    method = "reference-pose+direction-check" if directions else "reference-pose"
    pose_text = ", ".join(f"{n} {pose[n]:.4f}" for n in bus.names)
    notes = f"reference pose (rad): {pose_text}; {limits.samples} polls per motor"
    flipped = [n for n, r in directions.items() if r.direction != r.assumed]
    if flipped:
        notes += f"; direction flipped by the check: {', '.join(flipped)}"
    calibration = with_motors(base, entries, provenance_now(method, notes))
    return MotorCalibrationResult(
        calibration, readings, directions, _offset_warnings(base, calibration, bus.names)
    )


#: A re-calibration that moves an offset further than this (rad) from a measured one deserves a look.
OFFSET_CHANGE_WARNING_RAD = 0.3


def _offset_warnings(base: Calibration, new: Calibration, names: Sequence[str]) -> list[str]:
    """Large changes against a *measured* starting calibration: a leg out of pose, a swapped or re-zeroed motor."""
    if not base.provenance.motors.method.startswith("reference-pose"):
        return []
    warnings = []
    for name in names:
        old, now = base.motor(name), new.motor(name)
        change = now.offset - old.offset
        if old.direction == now.direction and abs(change) > OFFSET_CHANGE_WARNING_RAD:
            warnings.append(
                f"{name}: offset moved {change:+.3f} rad from the starting calibration: expected after a rebuild, "
                "a swapped motor or a firmware zero; otherwise check that this leg was in the reference pose"
            )
    return warnings
