"""IMU calibration: the robot at rest on a level surface for N seconds → roll/pitch offsets and gyro bias.

Samples are read through whatever carries the IMU's frames: the motor bus (``MotorBus(..., imu=imu)``, which
decodes IMU frames while it cycles; the motors get zero-gain commands and stay disabled) or the IMU's own bus
(``Imu.poll``). The file's axis mapping (``swap_roll_pitch``, signs) is applied first, so offsets and biases
are in the robot's body frame. The procedure refuses when it sees motion: angle or rate scatter above a
threshold, attitude drift between the first and last quarter, too few fresh samples, or an invalid filter.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from minitaur_hil.calibration.model import (
    IMU_MAX_ANGLE_OFFSET_RAD,
    IMU_MAX_GYRO_BIAS_RAD_S,
    Calibration,
    ImuCalibration,
    provenance_now,
    with_imu,
)
from minitaur_hil.calibration.refusal import CalibrationRefusedError, Problem
from minitaur_hil.can.imu import Imu, ImuSample
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand

#: Returns the IMU's latest sample after giving its frames a chance to arrive (one bus cycle or poll).
ImuPump = Callable[[], ImuSample]


def pump_through_motor_bus(bus: MotorBus) -> ImuPump:
    """One zero-gain cycle of every motor (no torque while disabled) per sample; the bus carries the IMU."""
    if bus.imu is None:
        raise ValueError("this MotorBus has no Imu attached: MotorBus(..., imu=Imu(config))")
    imu = bus.imu
    limp = [MotorCommand.limp()] * len(bus.names)

    def pump() -> ImuSample:
        bus.cycle(limp)
        return imu.latest()

    return pump


def pump_standalone(imu: Imu, poll_s: float = 0.005) -> ImuPump:
    """For an IMU on a bus of its own."""

    def pump() -> ImuSample:
        imu.poll(poll_s)
        return imu.latest()

    return pump


@dataclass(frozen=True)
class RestLimits:
    """How long to measure and what counts as motion."""

    duration_s: float = 5.0
    rate_hz: float = 100.0
    min_samples: int = 20
    #: Std of roll/pitch (rad) above which the robot is moving (0.1°).
    max_angle_std_rad: float = 0.002
    #: Std of roll/pitch rate (rad/s) above which the robot is moving (~10 gyro LSBs).
    max_rate_std_rad_s: float = 0.02
    #: Change of mean roll/pitch (rad) between the first and last quarter (a slow tilt, a settling stand).
    max_drift_rad: float = 0.003

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.rate_hz <= 0:
            raise ValueError("duration_s and rate_hz must be positive")


def collect_rest_samples(
    pump: ImuPump, limits: RestLimits, sleep: Callable[[float], None] = time.sleep
) -> tuple[list[ImuSample], int]:
    """Distinct fresh samples over ``limits.duration_s``; also the number of stale or invalid reads."""
    samples: list[ImuSample] = []
    stale = 0
    last_rx = -math.inf
    deadline = time.monotonic() + limits.duration_s
    period = 1.0 / limits.rate_hz
    while time.monotonic() < deadline:
        sample = pump()
        if not sample.fresh or sample.filter_valid is False:
            stale += 1
        elif sample.t_rx != last_rx:  # a new Euler frame, not the same sample read twice
            samples.append(sample)
            last_rx = sample.t_rx
        sleep(period)
    return samples, stale


@dataclass(frozen=True)
class RestStatistics:
    samples: int
    stale_reads: int
    roll_mean: float
    pitch_mean: float
    roll_rate_mean: float
    pitch_rate_mean: float
    roll_std: float
    pitch_std: float
    roll_rate_std: float
    pitch_rate_std: float
    roll_drift: float
    pitch_drift: float


def _drift(values: Sequence[float]) -> float:
    quarter = max(1, len(values) // 4)
    return statistics.fmean(values[-quarter:]) - statistics.fmean(values[:quarter])


def rest_statistics(samples: Sequence[ImuSample], stale: int, axes: ImuCalibration) -> RestStatistics:
    """Means, scatter and drift of body-frame readings (the axis mapping of ``axes`` applied)."""
    mapped = [(*axes.map_axes(s.roll, s.pitch), *axes.map_axes(s.roll_rate, s.pitch_rate)) for s in samples]
    roll, pitch, roll_rate, pitch_rate = (list(column) for column in zip(*mapped, strict=True))
    return RestStatistics(
        samples=len(samples),
        stale_reads=stale,
        roll_mean=statistics.fmean(roll),
        pitch_mean=statistics.fmean(pitch),
        roll_rate_mean=statistics.fmean(roll_rate),
        pitch_rate_mean=statistics.fmean(pitch_rate),
        roll_std=statistics.pstdev(roll),
        pitch_std=statistics.pstdev(pitch),
        roll_rate_std=statistics.pstdev(roll_rate),
        pitch_rate_std=statistics.pstdev(pitch_rate),
        roll_drift=_drift(roll),
        pitch_drift=_drift(pitch),
    )


def check_rest(stats: RestStatistics, limits: RestLimits) -> list[Problem]:
    """Every reason to refuse (empty: the robot was at rest and level enough)."""
    problems = []
    for axis in ("roll", "pitch"):
        std = getattr(stats, f"{axis}_std")
        rate_std = getattr(stats, f"{axis}_rate_std")
        drift = getattr(stats, f"{axis}_drift")
        mean = getattr(stats, f"{axis}_mean")
        bias = getattr(stats, f"{axis}_rate_mean")
        if std > limits.max_angle_std_rad or rate_std > limits.max_rate_std_rad_s:
            problems.append(
                Problem(
                    "imu",
                    "moving",
                    f"{axis} std {std:.4f} rad, {axis} rate std {rate_std:.4f} rad/s (limits "
                    f"{limits.max_angle_std_rad}, {limits.max_rate_std_rad_s}): keep the robot still",
                )
            )
        elif abs(drift) > limits.max_drift_rad:
            problems.append(
                Problem("imu", "moving", f"{axis} drifted {drift:+.4f} rad during the measurement")
            )
        if abs(mean) > IMU_MAX_ANGLE_OFFSET_RAD:
            problems.append(
                Problem(
                    "imu",
                    "out-of-range",
                    f"{axis} reads {math.degrees(mean):.1f}°: not on a level surface, or the IMU is mounted "
                    "tilted (or the axis mapping is wrong)",
                )
            )
        if abs(bias) > IMU_MAX_GYRO_BIAS_RAD_S:
            problems.append(
                Problem("imu", "out-of-range", f"{axis} rate reads {bias:+.3f} rad/s at rest: check the gyro")
            )
    return problems


@dataclass(frozen=True)
class ImuCalibrationResult:
    calibration: Calibration
    statistics: RestStatistics


def calibrate_imu(
    pump: ImuPump,
    base: Calibration,
    *,
    limits: RestLimits | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> ImuCalibrationResult:
    """Measure at rest and return ``base`` with a new IMU section (its axis mapping kept).

    :raises CalibrationRefusedError: on motion, too few fresh samples, a tilted surface or an implausible gyro.
    """
    limits = limits or RestLimits()
    samples, stale = collect_rest_samples(pump, limits, sleep)
    if len(samples) < limits.min_samples:
        raise CalibrationRefusedError(
            "IMU calibration",
            [
                Problem(
                    "imu",
                    "no-reply",
                    f"{len(samples)} fresh samples in {limits.duration_s} s (need {limits.min_samples}); "
                    f"{stale} stale or filter-invalid reads: is the IMU's CAN output enabled at this bit rate?",
                )
            ],
        )
    stats = rest_statistics(samples, stale, base.imu)
    problems = check_rest(stats, limits)
    if problems:
        raise CalibrationRefusedError("IMU calibration", problems)
    imu = base.imu.model_copy(
        update={
            "roll_offset": stats.roll_mean,
            "pitch_offset": stats.pitch_mean,
            "roll_rate_bias": stats.roll_rate_mean,
            "pitch_rate_bias": stats.pitch_rate_mean,
        }
    )
    notes = f"{limits.duration_s:.1f} s at rest, {stats.samples} samples"
    return ImuCalibrationResult(with_imu(base, imu, provenance_now("rest-average", notes)), stats)
