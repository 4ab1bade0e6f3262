"""The paper's reward and the terminal/truncation split."""

from __future__ import annotations

import numpy as np
import pytest

from minitaur_hil.config import RewardConfig, RobotConfig, SafetyConfig
from minitaur_hil.robot.legs import LegModel
from minitaur_hil.robot.mdp import (
    JointBand,
    accel_penalty,
    episode_outcome,
    episode_rewards,
    fall_reason,
    front_leg_penalty,
    joint_limit_penalty,
    step_reward,
)
from minitaur_hil.safety.reasons import ReasonCode

NOMINAL = np.full(8, 2.0)


DT = 0.02  # the paper's 50 Hz policy


def test_forward_term_is_a_velocity_by_default() -> None:
    z = np.zeros(8)
    terms = step_reward(
        RewardConfig(), policy_dt_s=DT, x_next=0.03, x_prev=0.01, actions=(z, z, z), roll=0.0,
        motor_angles=NOMINAL,
    )  # fmt: skip
    # 2 cm in one 20 ms step is 1 m/s: the forward term is 1.0 at w1 = 1.
    assert np.isclose(terms.total, 1.0) and terms.accel == 0 and terms.front == 0


def test_paper_displacement_form_is_selectable() -> None:
    z = np.zeros(8)
    cfg = RewardConfig(forward="displacement")
    terms = step_reward(
        cfg, policy_dt_s=DT, x_next=0.03, x_prev=0.01, actions=(z, z, z), roll=0.0, motor_angles=NOMINAL
    )
    assert np.isclose(terms.forward, 0.02)  # w1 (x_{t+1} − x_t), m per step


def test_forward_speed_is_clipped() -> None:
    z = np.zeros(8)
    cfg = RewardConfig(forward_clip_m_s=1.5)
    jump = step_reward(
        cfg, policy_dt_s=DT, x_next=1.0, x_prev=0.0, actions=(z, z, z), roll=0.0, motor_angles=NOMINAL
    )  # a 1 m mocap jump in one step
    assert np.isclose(jump.forward, 1.5)
    back = step_reward(
        cfg, policy_dt_s=DT, x_next=-1.0, x_prev=0.0, actions=(z, z, z), roll=0.0, motor_angles=NOMINAL
    )
    assert np.isclose(back.forward, -1.5)


def test_accel_is_second_difference() -> None:
    a = np.full(8, 1.0)
    assert accel_penalty(a, a, a) == 0.0  # constant action: no acceleration
    assert np.isclose(accel_penalty(a, np.zeros(8), np.zeros(8)), 1.0)
    assert np.isclose(accel_penalty(np.zeros(8), a, np.zeros(8), "sum_abs"), 16.0)


def test_front_penalty_on_negative_q() -> None:
    legs = LegModel()
    swing = np.array([0.5, 0.0, 0.5, 0.0])  # front legs swung 0.5 rad backward: q = −swing = −0.5 < −0.3
    m = legs.leg_pose_to_motor_angles(swing, np.full(4, 2.0))
    assert np.isclose(front_leg_penalty(m, -0.3), 2 * 0.2)
    swing_back_legs = np.array([0.0, 0.5, 0.0, 0.5])
    assert front_leg_penalty(legs.leg_pose_to_motor_angles(swing_back_legs, np.full(4, 2.0)), -0.3) == 0.0


def test_roll_weight() -> None:
    z = np.zeros(8)
    terms = step_reward(
        RewardConfig(), policy_dt_s=DT, x_next=0, x_prev=0, actions=(z, z, z), roll=-0.2, motor_angles=NOMINAL
    )
    assert np.isclose(terms.total, -0.5 * 0.2)


@pytest.mark.parametrize("forward", ["velocity", "displacement"])
def test_episode_rewards_match_step_rewards(forward: str) -> None:
    rng = np.random.default_rng(0)
    steps = 20
    x = np.cumsum(rng.normal(0.01, 0.005, steps + 1))
    actions = rng.uniform(-1, 1, (steps, 8))
    roll = rng.normal(0, 0.1, steps)
    motors = 2.0 + rng.normal(0, 0.6, (steps, 8))  # some past the joint limits [0.5, 3.2]
    cfg = RewardConfig(forward=forward)
    band = JointBand.for_robot(RobotConfig())
    batch = episode_rewards(cfg, x, actions, roll, motors, policy_dt_s=DT, joint_band=band)
    assert np.any(joint_limit_penalty(motors, band) > 0)
    padded = np.vstack([np.zeros((2, 8)), actions])
    for t in range(steps):
        terms = step_reward(
            cfg,
            policy_dt_s=DT,
            x_next=x[t + 1],
            x_prev=x[t],
            actions=(padded[t + 2], padded[t + 1], padded[t]),
            roll=roll[t],
            motor_angles=motors[t],
            joint_band=band,
        )
        assert np.isclose(batch[t], terms.total)


def test_joint_limit_cost_is_zero_inside_the_commandable_range_and_w_per_motor_at_the_trip() -> None:
    robot = RobotConfig()
    band = JointBand.for_robot(robot)
    legs = robot.legs
    reach = legs.extension_scale_rad + legs.swing_scale_rad
    # The band starts where the action mapping can no longer command (nominal 2.0 ± 1.0 rad), inside the
    # joint limits [0.5, 3.2]; it reaches w per motor where the watchdog trips (the limits ± 0.25 rad).
    assert (band.low, band.high) == (legs.nominal_extension_rad - reach, legs.nominal_extension_rad + reach)
    assert (band.trip_low, band.trip_high) == (
        legs.joint_min_rad - robot.safety.joint_margin_rad,
        legs.joint_max_rad + robot.safety.joint_margin_rad,
    )
    z = np.zeros(8)

    def cost(angles: np.ndarray, w: float = 1.0) -> float:
        return step_reward(
            RewardConfig(w_joint_limit=w), policy_dt_s=DT, x_next=0, x_prev=0, actions=(z, z, z), roll=0.0,
            motor_angles=angles, joint_band=band,
        ).joint  # fmt: skip

    assert cost(np.linspace(band.low, band.high, 8)) == 0.0  # all a policy can command, the edges included
    assert cost(np.full(8, legs.joint_max_rad)) > 0.0  # past the commandable range: pushed there, costed
    at_trip = np.full(8, 2.0)
    at_trip[3] = band.trip_high
    assert np.isclose(cost(at_trip), 1.0) and np.isclose(cost(at_trip, w=2.5), 2.5)
    halfway = np.full(8, 2.0)
    halfway[[0, 5]] = [(band.low + band.trip_low) / 2, (band.high + band.trip_high) / 2]
    assert np.isclose(cost(halfway), 2 * 0.25)  # quadratic: half the way costs a quarter, per motor
    assert cost(at_trip, w=0.0) == 0.0  # off
    nan = at_trip.copy()
    nan[0] = np.nan  # a missed reply costs nothing, and does not hide the motor past its limit
    assert np.isclose(cost(nan), 1.0)
    terms = step_reward(
        RewardConfig(), policy_dt_s=DT, x_next=0, x_prev=0, actions=(z, z, z), roll=0.0, motor_angles=at_trip,
        joint_band=band,
    )  # fmt: skip
    assert np.isclose(terms.total, -RewardConfig().w_joint_limit)  # the reward pays it at its default weight
    assert RewardConfig().w_joint_limit == 2.0


def test_fall_and_outcome() -> None:
    cfg = SafetyConfig()
    assert fall_reason(0.0, 0.0, 0.2, cfg) is None
    assert fall_reason(0.6, 0.0, 0.2, cfg) is ReasonCode.FALL_TILT
    assert fall_reason(0.0, -0.6, None, cfg) is ReasonCode.FALL_TILT
    assert fall_reason(0.0, 0.0, 0.05, cfg) is ReasonCode.FALL_HEIGHT
    assert episode_outcome(ReasonCode.FALL_TILT) == (True, False)
    assert episode_outcome(ReasonCode.TIME_LIMIT) == (False, True)
    assert episode_outcome(ReasonCode.MOCAP_STALE) == (False, True)
