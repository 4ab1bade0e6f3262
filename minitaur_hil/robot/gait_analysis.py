"""What gait a leg motion is: stride frequency, footfalls, duty factor, phase offsets between the legs, the gait's
name, swing amplitude, and the cost of transport. Pure numpy on the measured leg poses (robot.legs' swing and
extension, rad), so the same numbers come from the emulator and the robot.

Footfalls are estimated from the leg motion: a leg is in stance while its toe moves backward relative to the
body (swing rising: positive swing moves the toe backward) with the leg extended beyond its median extension,
i.e. while it pushes the body forward. Phase offsets are how far each leg's swing lags the front-left leg's at
the stride frequency. Leg order (as in the action): FL, BL, FR, BR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "GAIT_TEMPLATES",
    "GaitAnalysis",
    "analyse_gait",
    "cost_of_transport",
    "dominant_frequency_hz",
    "estimate_stance",
    "leg_poses",
    "name_gait",
]

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.81
#: Leg swing (rad, standard deviation, detrended) below which there is no gait to name.
STILL_SWING_RAD = 0.05
#: Two-beat gaits by the phase of each leg (FL, BL, FR, BR) relative to FL, rad.
GAIT_TEMPLATES: dict[str, tuple[float, float, float, float]] = {
    "trot": (0.0, math.pi, math.pi, 0.0),  # diagonal pairs together
    "pace": (0.0, 0.0, math.pi, math.pi),  # left pair, then right pair
    "bound": (0.0, math.pi, 0.0, math.pi),  # front pair, then back pair
    "pronk": (0.0, 0.0, 0.0, 0.0),  # all four together
}
#: The cost of transport needs at least this much forward travel, m.
MIN_TRANSPORT_M = 0.25
#: A template matches when the legs' mean phase error is below this (rad); a walk's gaps are a quarter ± this.
MATCH_RAD = math.pi / 6


@dataclass(frozen=True)
class GaitAnalysis:
    stride_hz: float
    duty_factor: tuple[float, ...]  # per leg, the share of the time in stance
    phase_rad: tuple[float, ...]  # per leg, its lag after FL, in [0, 2π)
    gait: str  # trot, pace, bound, pronk, walk, irregular, or stand
    swing_amplitude_rad: float  # mean over the legs of half the swing's peak-to-peak (5th-95th percentile)


def leg_poses(motor_angles: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Swing and extension, (T, 4) each, of (T, 8) motor angles (robot.legs' convention, row by row)."""
    from minitaur_hil.robot.legs import LegModel

    rows = [LegModel.motor_angles_to_leg_pose(m) for m in np.asarray(motor_angles, dtype=np.float64)]
    if not rows:
        return np.zeros((0, 4)), np.zeros((0, 4))
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


def _detrended(x: FloatArray) -> FloatArray:
    t = np.arange(x.shape[0], dtype=np.float64)
    slope, offset = np.polyfit(t, x, 1)
    return np.asarray(x - (np.outer(t, slope) + offset))


def dominant_frequency_hz(
    signals: FloatArray, dt_s: float, low_hz: float = 0.5, high_hz: float = 10.0
) -> float:
    """The frequency with the most power in ``signals`` (T, k), summed over columns, within [low, high] Hz.

    0.0 when the signals are too short or hardly move (std below :data:`STILL_SWING_RAD` after removing a linear
    trend, such as the legs settling after the stand-up).
    """
    x = np.asarray(signals, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.shape[0] < 16 or not np.all(np.isfinite(x)):
        return 0.0
    x = _detrended(x)
    if float(np.max(np.std(x, axis=0))) < STILL_SWING_RAD:
        return 0.0
    window = np.hanning(x.shape[0])[:, None]
    power = np.sum(np.abs(np.fft.rfft(x * window, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(x.shape[0], dt_s)
    band = (freqs >= low_hz) & (freqs <= high_hz)
    if not band.any():
        return 0.0
    return float(freqs[band][np.argmax(power[band])])


def estimate_stance(swing: FloatArray, extension: FloatArray) -> NDArray[np.bool_]:
    """(T, 4) booleans: stance where the toe moves backward (swing rising) with the leg extended past the middle
    of its extension range (between its 5th and 95th percentiles; not the median, which would cap the duty
    factor at one half and miss a leg held extended most of the stride)."""
    rising = np.gradient(np.asarray(swing, dtype=np.float64), axis=0) > 0.0
    ext = np.asarray(extension, dtype=np.float64)
    low, high = np.nanpercentile(ext, [5, 95], axis=0)
    extended = ext > (low + high) / 2.0
    return np.asarray(rising & extended, dtype=bool)


def _circular_error(phases: FloatArray, template: tuple[float, ...]) -> float:
    diff = np.angle(np.exp(1j * (np.asarray(phases) - np.asarray(template))))
    return float(np.mean(np.abs(diff)))


def name_gait(phase_rad: FloatArray) -> str:
    """``walk`` for four beats a quarter of a stride apart; else the nearest two-beat gait (trot, pace, bound,
    pronk) within :data:`MATCH_RAD` mean phase error; ``irregular`` otherwise."""
    ordered = np.sort(np.mod(phase_rad, 2 * math.pi))
    gaps = np.diff(np.concatenate([ordered, [ordered[0] + 2 * math.pi]]))
    if np.all(np.abs(gaps - math.pi / 2) < MATCH_RAD):
        return "walk"
    errors = {name: _circular_error(phase_rad, template) for name, template in GAIT_TEMPLATES.items()}
    best = min(errors, key=errors.__getitem__)
    return best if errors[best] < MATCH_RAD else "irregular"


def analyse_gait(swing: FloatArray, extension: FloatArray, dt_s: float) -> GaitAnalysis:
    """The gait of (T, 4) measured swing and extension sampled every ``dt_s`` seconds."""
    swing = np.asarray(swing, dtype=np.float64)
    extension = np.asarray(extension, dtype=np.float64)
    stride = dominant_frequency_hz(swing, dt_s)
    p5, p95 = np.percentile(swing, [5, 95], axis=0) if len(swing) else (np.zeros(4), np.zeros(4))
    amplitude = float(np.mean((p95 - p5) / 2.0))
    if stride == 0.0:
        return GaitAnalysis(0.0, (0.0,) * 4, (0.0,) * 4, "stand", amplitude)
    duty = estimate_stance(swing, extension).mean(axis=0)
    t = np.arange(len(swing)) * dt_s
    component = np.exp(-2j * math.pi * stride * t) @ _detrended(swing)
    # How far each leg lags FL (the gait-diagram convention): a leg a quarter stride behind FL is at π/2.
    phase = np.mod(np.angle(component[0]) - np.angle(component), 2 * math.pi)
    return GaitAnalysis(
        stride_hz=stride,
        duty_factor=tuple(float(d) for d in duty),
        phase_rad=tuple(float(p) for p in phase),
        gait=name_gait(phase),
        swing_amplitude_rad=amplitude,
    )


def cost_of_transport(mechanical_energy_j: float, mass_kg: float, distance_m: float) -> float:
    """E / (m g d): dimensionless; NaN when the robot moved forward less than :data:`MIN_TRANSPORT_M` (the ratio
    means nothing for a robot standing still) or the mass is unknown."""
    if not (mass_kg > 0.0 and distance_m >= MIN_TRANSPORT_M and math.isfinite(mechanical_energy_j)):
        return math.nan
    return float(mechanical_energy_j / (mass_kg * GRAVITY_M_S2 * distance_m))
