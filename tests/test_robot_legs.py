"""Leg model: the reference conversion, its inverse, smoothing schedule, joint and rate limits."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from minitaur_hil.config import LegConfig
from minitaur_hil.robot.legs import CommandShaper, LegModel, smoothing_weight

actions = st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8).map(np.array)


def test_reference_formula() -> None:
    # m[2i] = ext − (−1)^(i//2)·swing, m[2i+1] = ext + (−1)^(i//2)·swing (docs/reference/minitaur_sim.md §10).
    swing = np.array([0.1, -0.2, 0.3, -0.4])
    ext = np.array([2.0, 1.8, 2.2, 1.9])
    m = LegModel.leg_pose_to_motor_angles(swing, ext)
    for i in range(4):
        sign = (-1.0) ** (i // 2)
        assert np.isclose(m[2 * i], ext[i] - sign * swing[i])
        assert np.isclose(m[2 * i + 1], ext[i] + sign * swing[i])


@given(actions)
def test_inverse_round_trip(action: np.ndarray) -> None:
    legs = LegModel()
    swing, ext = legs.action_to_leg_pose(action)
    back_swing, back_ext = legs.motor_angles_to_leg_pose(legs.leg_pose_to_motor_angles(swing, ext))
    assert np.allclose(back_swing, swing) and np.allclose(back_ext, ext)


def test_nominal_pose_and_scale() -> None:
    legs = LegModel()
    assert np.allclose(legs.nominal_motor_angles(), 2.0)
    action = np.zeros(8)
    action[4] = 1.0  # FL extension +0.5
    m = legs.action_to_motor_angles(action)
    assert np.allclose(m[:2], 2.5) and np.allclose(m[2:], 2.0)


def test_smoothing_schedule_fades_over_50_episodes() -> None:
    cfg = LegConfig()
    weights = [smoothing_weight(e, cfg) for e in range(60)]
    assert weights[0] == cfg.smoothing_initial
    assert all(a > b for a, b in itertools.pairwise(weights[:50]))
    assert all(w == 0.0 for w in weights[50:])


def test_shaper_rate_and_joint_limits() -> None:
    cfg = LegConfig(max_rate_rad_s=10.0, joint_min_rad=1.6, joint_max_rad=2.3)
    shaper = CommandShaper(LegModel(cfg), policy_period_s=0.02)
    shaper.reset(episode_index=100, start_angles=np.full(8, 2.0))
    q = shaper.shape(np.ones(8))  # target far away: at most 0.2 rad per step
    assert np.all(np.abs(q - 2.0) <= 0.2 + 1e-12)
    for _ in range(20):
        q = shaper.shape(np.ones(8))
    assert np.all(q <= 2.3) and np.all(q >= 1.6)
    assert shaper.rate_limited_steps >= 1 and shaper.joint_limited_steps >= 1


def test_smoothing_lags_in_early_episodes_only() -> None:
    legs = LegModel(LegConfig(max_rate_rad_s=200.0))
    early, late = CommandShaper(legs, 0.02), CommandShaper(legs, 0.02)
    early.reset(0, legs.nominal_motor_angles())
    late.reset(50, legs.nominal_motor_angles())
    action = np.zeros(8)
    action[4:] = 0.5  # every motor's target 2.25 rad
    target = legs.action_to_motor_angles(action)
    assert np.allclose(late.shape(action), target)
    first = early.shape(action)
    assert np.all(np.abs(first - target) > 0.05)
