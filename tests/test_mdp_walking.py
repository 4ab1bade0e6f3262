"""The MDP's optimum is walking: a scripted trot, run through the full emulator path (control loop, MIT CAN frames,
NatNet poses), must outscore standing still under the default reward, and the episode must not be cut short.

The same two episodes, scored with the paper's literal per-step displacement, show why the velocity form is the
default: there standing still wins.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from minitaur_hil.config import RewardConfig, RobotConfig, load_robot_config, parse_robot_config
from minitaur_hil.control.evaluation import EvaluationReport, episode_metrics, run_policies
from minitaur_hil.control.opened_robot import OpenedRobot, open_robot
from minitaur_hil.robot.gaits import OpenLoopTrot, Stand


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return load_robot_config(None)


@pytest.fixture(scope="module")
def session(config: RobotConfig) -> Iterator[OpenedRobot]:
    with open_robot(config) as robot:
        yield robot


@pytest.fixture(scope="module")
def stand_and_trot(config: RobotConfig, session: OpenedRobot) -> tuple[EvaluationReport, EvaluationReport]:
    reports = [
        run_policies(config, [(name, None, policy)], 1, auto_reset=True, say=lambda _: None, session=session)[
            0
        ]
        for name, policy in (("stand", Stand()), ("trot", OpenLoopTrot()))
    ]
    return reports[0], reports[1]


def test_the_trot_walks_upright_for_the_whole_episode(
    stand_and_trot: tuple[EvaluationReport, EvaluationReport], config: RobotConfig
) -> None:
    _, trot = stand_and_trot
    episode = trot.episodes[0]
    assert episode.end_reason == "time_limit" and episode.steps == config.episode.max_steps
    assert episode.upright_speed_m_s >= 0.3 and episode.upright_fraction == 1.0
    assert 2.0 < episode.gait_hz < 3.0  # the scripted 2.5 Hz, found in the measured swing
    assert episode.gait == "trot" and all(0.2 < d < 0.7 for d in episode.duty_factor)
    assert 0.3 < episode.cost_of_transport < 3.0  # the emulated robot's own mass, the motors' work
    result = trot.results[0]
    assert result.truncated and not result.terminated  # a time limit bootstraps


def test_walking_outscores_standing_by_more_than_standing_scores(
    stand_and_trot: tuple[EvaluationReport, EvaluationReport],
) -> None:
    stand, trot = stand_and_trot
    r_stand, r_trot = stand.episodes[0].episode_return, trot.episodes[0].episode_return
    assert stand.episodes[0].gait == "stand" and abs(stand.episodes[0].upright_speed_m_s) < 0.02
    # "Far above": the margin is many times the size of standing's own return.
    assert r_trot - r_stand > 100.0 * max(abs(r_stand), 1.0), (r_stand, r_trot)
    terms = trot.episodes[0].reward_terms
    assert terms["forward"] > 10 * (terms["accel"] + terms["roll"] + terms["front"])


def test_the_papers_literal_displacement_form_prefers_standing(
    stand_and_trot: tuple[EvaluationReport, EvaluationReport], config: RobotConfig
) -> None:
    literal = config.model_copy(update={"reward": RewardConfig(forward="displacement")})
    stand, trot = (episode_metrics(r.results[0], literal) for r in stand_and_trot)
    assert stand.episode_return > trot.episode_return  # why the velocity form is the default
    # The forward term is the same progress either way: per step in m, or per second in m/s.
    velocity_form = stand_and_trot[1].episodes[0].reward_terms["forward"]
    assert trot.reward_terms["forward"] == pytest.approx(velocity_form / config.rates.policy_hz)


def test_the_emulator_workspace_lets_a_1_m_s_gait_run_500_steps() -> None:
    emulated = load_robot_config(None)
    reach = 1.0 * emulated.episode.max_steps / emulated.rates.policy_hz  # 10 m
    for low, high in (emulated.safety.workspace_x_m, emulated.safety.workspace_y_m):
        assert low <= -reach and high >= reach
    # A robot file's own box is kept, and the hardware default (a lab floor) is unchanged.
    own = parse_robot_config({"safety": {"workspace_x_m": [-1.0, 2.0]}})
    assert own.safety.workspace_x_m == (-1.0, 2.0) and own.safety.workspace_y_m[1] >= reach
    from minitaur_hil.config import SafetyConfig

    assert SafetyConfig().workspace_x_m == (-1.5, 4.0)


def test_the_action_range_expresses_the_walking_trot(config: RobotConfig) -> None:
    trot = OpenLoopTrot()
    actions = np.array([trot(np.zeros(112)) for _ in range(100)])
    assert np.all(np.abs(actions) <= 1.0)
    # Full amplitude is needed (half does not lift the feet) and stays within the joint limits.
    from minitaur_hil.robot.legs import LegModel

    legs = LegModel(config.legs)
    angles = np.array([legs.action_to_motor_angles(a) for a in actions])
    assert angles.min() >= config.legs.joint_min_rad and angles.max() <= config.legs.joint_max_rad
    assert math.isclose(float(np.abs(actions[50:, :4]).max()), 1.0, abs_tol=0.02)


def test_smoothing_ends_after_its_episodes(config: RobotConfig) -> None:
    from minitaur_hil.robot.legs import smoothing_weight

    n = config.legs.smoothing_episodes
    assert n == 50 and smoothing_weight(0, config.legs) == pytest.approx(0.8)
    assert smoothing_weight(n - 1, config.legs) > 0.0
    assert all(smoothing_weight(k, config.legs) == 0.0 for k in (n, n + 1, 10 * n))
