"""Gait analysis on synthetic leg motions whose gait is known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from minitaur_hil.robot.gait_analysis import (
    GAIT_TEMPLATES,
    analyse_gait,
    cost_of_transport,
    dominant_frequency_hz,
    name_gait,
)

DT = 0.02


def legs(phases: tuple[float, ...], hz: float = 2.0, seconds: float = 8.0, lag: float = -math.pi / 4):
    """Swing s·sin(ωt − φ) and extension 2 + e·cos(ωt − φ + δ) per leg (FL, BL, FR, BR): leg i lags FL by φ_i."""
    t = np.arange(int(seconds / DT))[:, None] * DT
    theta = 2 * math.pi * hz * t - np.asarray(phases)
    return 0.3 * np.sin(theta), 2.0 + 0.3 * np.cos(theta + lag)


@pytest.mark.parametrize("name", sorted(GAIT_TEMPLATES))
def test_each_two_beat_gait_is_named_with_its_phases(name: str) -> None:
    swing, extension = legs(GAIT_TEMPLATES[name])
    gait = analyse_gait(swing, extension, DT)
    assert gait.gait == name and gait.stride_hz == pytest.approx(2.0, abs=0.13)
    error = np.angle(np.exp(1j * (np.array(gait.phase_rad) - np.array(GAIT_TEMPLATES[name]))))
    assert np.all(np.abs(error) < 0.1)
    assert gait.swing_amplitude_rad == pytest.approx(
        0.3 * math.sin(math.radians(72)), rel=0.05
    )  # 5th–95th pct


def test_a_four_beat_walk_and_an_irregular_pattern() -> None:
    walk = (0.0, math.pi / 2, 3 * math.pi / 2, math.pi)  # FL, BL a quarter later, then BR, then FR
    gait = analyse_gait(*legs(walk), DT)
    assert gait.gait == "walk"
    error = np.angle(np.exp(1j * (np.array(gait.phase_rad) - np.array(walk))))
    assert np.all(np.abs(error) < 0.1)  # reported as lags after FL, in the order the feet move
    assert name_gait(np.array([0.0, 0.4, 2.0, 2.3])) == "irregular"


def test_a_leg_extended_most_of_the_stride_has_a_duty_factor_above_one_half() -> None:
    t = np.arange(400)[:, None] * DT
    theta = 2 * math.pi * 2.0 * t + np.array(GAIT_TEMPLATES["trot"])
    swing = 0.3 * np.sin(theta)
    # Extended (flat at the top) whenever the toe moves back, and a bit before and after: 60 % of the stride.
    extension = 2.0 + 0.3 * (np.cos(theta) > -0.31)
    duty = analyse_gait(swing, extension, DT).duty_factor
    assert all(0.45 < d <= 0.55 for d in duty)  # the toe moves back half the stride: that bounds stance
    held = 2.0 + 0.3 * (np.cos(theta) > -0.9)  # extended 85 % of the time
    assert all(d > 0.45 for d in analyse_gait(swing, held, DT).duty_factor)  # a median threshold gave 0


def test_duty_factor_follows_the_extension_lag() -> None:
    # δ = 0: the leg is extended exactly while the toe moves back (half the stride); δ = π: never.
    full = analyse_gait(*legs(GAIT_TEMPLATES["trot"], lag=0.0), DT)
    none = analyse_gait(*legs(GAIT_TEMPLATES["trot"], lag=math.pi), DT)
    assert all(d == pytest.approx(0.5, abs=0.05) for d in full.duty_factor)
    assert all(d < 0.05 for d in none.duty_factor)


def test_standing_legs_and_a_settling_drift_are_no_gait() -> None:
    t = np.arange(400)[:, None] * DT
    settling = 0.3 * t / t[-1] + 0.001 * np.sin(2 * math.pi * 3 * t)  # a slow sag, a tremor
    gait = analyse_gait(np.repeat(settling, 4, axis=1), np.full((400, 4), 2.0), DT)
    assert gait.gait == "stand" and gait.stride_hz == 0.0
    assert dominant_frequency_hz(np.zeros((10, 4)), DT) == 0.0


def test_cost_of_transport() -> None:
    assert cost_of_transport(98.1, 2.0, 5.0) == pytest.approx(1.0)
    assert math.isnan(cost_of_transport(10.0, 2.0, 0.01))  # standing still
    assert math.isnan(cost_of_transport(10.0, math.nan, 5.0))  # mass unknown
