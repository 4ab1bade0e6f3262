"""The legs in 3D (issue 26.2): the forward kinematics puts every knee and toe where the emulator's physics has
them, and an episode log's ``/robot_scene`` draws the robot where the emulator had it, within millimetres."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb
import pytest
from mcap.reader import make_reader

from minitaur_hil.config import load_robot_config
from minitaur_hil.control.evaluation import run_policies
from minitaur_hil.control.opened_robot import open_robot
from minitaur_hil.control.records import StepRecord
from minitaur_hil.emulator.world import MinitaurWorld, WorldConfig
from minitaur_hil.logs import channels
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.robot.gaits import OpenLoopTrot
from minitaur_hil.robot.kinematics import knee_joint_angles, leg_points
from minitaur_hil.robot.scene import robot_scene

MM = 1e-3


def _scene_points(message: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Knees (8, 3) and toes (4, 3) back out of a scene message's line strips (hip, knee, toe, knee, hip)."""
    (entity,) = message["entities"]
    assert len(entity["lines"]) == 4 and len(entity["spheres"]) == 4 and len(entity["cubes"]) == 1
    knees, toes = [], []
    for line in entity["lines"]:
        p = np.array([[v["x"], v["y"], v["z"]] for v in line["points"]])
        knees += [p[1], p[3]]
        toes.append(p[2])
    return np.array(knees), np.array(toes)


def test_the_kinematics_put_knees_and_toes_where_the_physics_has_them() -> None:
    rng = np.random.default_rng(7)
    with MinitaurWorld(WorldConfig()) as world:
        world.reset()
        for _ in range(6):  # a few random leg poses, each held long enough for the linkage to settle
            q_des = np.pi / 2 + rng.uniform(-0.5, 0.5, 8)
            for _ in range(150):
                world.command(q_des, np.zeros(8), np.full(8, 1.5), np.full(8, 0.02), np.zeros(8), np.ones(8))
                world.step(1)
            pos, quat = world.base_pose()
            points = leg_points(np.array(pos), np.array(quat), world.q)
            knees, toes = world.leg_link_points()
            assert np.abs(points.knees.reshape(8, 3) - knees).max() < 0.5 * MM
            assert np.abs(points.toes - toes).max() < 3 * MM
            assert np.isfinite(points.hips).all()
            # The passive knees a replay sets (render) are the physics' own, closing each leg's linkage.
            physics_knees = [pb.getJointState(world.robot, k, physicsClientId=world._client)[0]
                             for k in world._knee_ids]  # fmt: skip
            assert np.abs(knee_joint_angles(world.q) - physics_knees).max() < 0.01


def test_a_leg_with_an_unknown_angle_is_left_out_not_drawn_wrong() -> None:
    q = np.full(8, np.pi / 2)
    q[1] = np.nan  # FL-R did not reply this cycle
    points = leg_points(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), q)
    assert np.isnan(points.toes[0]).all() and np.isfinite(points.toes[1:]).all()
    assert len(robot_scene(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), q)["entities"][0]["lines"]) == 3


@pytest.mark.timeout(300)
def test_an_episode_log_draws_the_robot_where_the_emulator_had_it(tmp_path: Path) -> None:
    """A trot through the full path (CAN, NatNet): each step's scene, as the log holds it, against the
    emulator's own links at that step (lockstep: the sink runs between steps)."""
    config = load_robot_config(None)
    config = config.model_copy(update={"episode": config.episode.model_copy(update={"max_steps": 60})})
    truth: list[tuple[np.ndarray, np.ndarray]] = []
    recorder = EpisodeRecorder(tmp_path, {}, {"config_hash": "test"}, fsync=False)
    recorder.start_episode(0, t_ns=1_000)
    with open_robot(config) as session:
        assert session.emulator is not None
        world = session.emulator.world

        def sink(record: StepRecord) -> None:
            truth.append(world.leg_link_points())
            recorder.log(
                channels.ROBOT_SCENE, 1_000 + record.step, record.to_messages()[channels.ROBOT_SCENE]
            )

        run_policies(config, [("trot", None, OpenLoopTrot())], 1, auto_reset=True, say=lambda _: None,
                     session=session, live=sink)  # fmt: skip
    recorder.end_episode({"steps": len(truth)}, t_ns=10_000)
    recorder.close()
    with (tmp_path / "000000.mcap").open("rb") as stream:
        logged = [
            json.loads(message.data)
            for _, channel, message in make_reader(stream).iter_messages()
            if channel.topic == channels.ROBOT_SCENE
        ]
    assert len(logged) == len(truth) >= 50
    worst_knee = worst_toe = 0.0
    for message, (knees, toes) in zip(logged, truth, strict=True):
        got_knees, got_toes = _scene_points(message)
        worst_knee = max(worst_knee, float(np.linalg.norm(got_knees - knees, axis=1).max()))
        worst_toe = max(worst_toe, float(np.linalg.norm(got_toes - toes, axis=1).max()))
    # The scene is drawn from what the loop measured: the NatNet pose (up to one 120 Hz frame old) and the
    # encoders' angles through the CAN frames' 16-bit quantisation, not from the physics itself.
    assert worst_knee < 8 * MM and worst_toe < 8 * MM, (worst_knee, worst_toe)
    print(f"worst knee {worst_knee / MM:.2f} mm, worst toe {worst_toe / MM:.2f} mm")
