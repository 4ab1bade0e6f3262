"""The Gymnasium env: the emulated robot through the product's own path, as Gymnasium and its peers expect it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
pytest.importorskip("pybullet")

from minitaur_hil.gym_env import ENV_ID, MinitaurEnv

MAKE_ID = f"minitaur_hil.gym_env:{ENV_ID}"  # Gymnasium imports the module named before the colon


@pytest.fixture
def env() -> Any:
    made = gymnasium.make(MAKE_ID, max_steps=40, emulator={"start_jitter_rad": 0.05})
    yield made
    made.close()


def test_gymnasiums_own_checker_passes(env: Any) -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (112,) and env.action_space.shape == (8,)


def test_a_step_is_the_control_loops_step(env: Any) -> None:
    """The same actions through the env and through the control loop directly (a fresh emulator each, the
    same seed): the same policy inputs, the same rewards, the same end."""
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.opened_robot import open_robot

    rng = np.random.default_rng(7)
    actions = rng.uniform(-1, 1, (40, 8)).astype(np.float32)
    obs, _ = env.reset()
    seen, rewards = [obs], []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        seen.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    assert truncated and info["end_reason"] == "time_limit" and len(rewards) == 40

    config = load_robot_config(None)
    with open_robot(config, emulator_options={"start_jitter_rad": 0.05}) as robot:
        robot.reset_robot()  # what the env's reset does before the episode
        loop = ControlLoop(config, robot.io, robot.clock)
        replay = iter(actions)
        result = loop.run_episode(lambda _: next(replay).astype(np.float64), max_steps=40, episode_index=0)
    np.testing.assert_allclose(np.array(seen), result.policy_inputs.astype(np.float32), atol=1e-6)
    # The rewards are the loop's own, up to the mocap: poses reach the loop over UDP even in lockstep, and the
    # newest one it finds may be one 120 Hz frame later in one run than in the other. A step without a fresh
    # pose has no forward term (the loop's NaN, the env's 0 m/s; its penalties still count).
    rewards_arr, direct = np.array(rewards), result.rewards
    known = np.isfinite(direct)
    assert known.mean() > 0.8
    close = np.abs(rewards_arr[known] - direct[known]) < 1e-4
    assert close.mean() > 0.5 and np.all(np.abs(rewards_arr[known] - direct[known]) < 0.1)
    assert np.all(np.isfinite(rewards_arr)) and np.any(np.abs(rewards_arr) > 0)


def test_seeds_repeat_and_differ(env: Any) -> None:
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    other, _ = env.reset(seed=12)
    assert np.array_equal(first, again) and not np.array_equal(first, other)


def test_a_reset_mid_episode_safe_stops_and_close_leaves_the_motors_disabled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    made = gymnasium.make(MAKE_ID, max_steps=40)
    inner: MinitaurEnv = made.unwrapped
    robot, emulator = inner._robot, inner._robot.emulator
    assert emulator is not None
    enabled_at: dict[str, list[bool]] = {}
    reset_robot, close_robot = robot.reset_robot, robot.close

    def reset_and_look() -> None:
        enabled_at.setdefault("reset", list(emulator.status()["motors_enabled"]))
        reset_robot()

    def close_and_look() -> None:
        enabled_at["close"] = list(emulator.status()["motors_enabled"])
        close_robot()

    made.reset()
    for _ in range(5):
        made.step(made.action_space.sample())
    assert all(emulator.status()["motors_enabled"])  # mid-episode: driven
    enabled_at.clear()
    monkeypatch.setattr(robot, "reset_robot", reset_and_look)
    monkeypatch.setattr(robot, "close", close_and_look)
    made.reset()  # the episode in flight ends with a SafeStop before the robot is reset for the next
    assert enabled_at["reset"] == [False] * 8
    made.step(made.action_space.sample())
    made.close()  # mid-episode again: SafeStop, then the robot closes
    assert enabled_at["close"] == [False] * 8


def test_a_hardware_robot_file_is_refused() -> None:
    shipped = Path(__file__).resolve().parents[1] / "examples" / "bench_robot.toml"
    with pytest.raises(ValueError, match="emulator only"):
        MinitaurEnv(robot_file=shipped)


def test_a_peers_sac_trains_on_it() -> None:
    sb3 = pytest.importorskip("stable_baselines3")
    made = gymnasium.make(MAKE_ID, max_steps=50)
    try:
        model = sb3.SAC("MlpPolicy", made, learning_starts=60, batch_size=32, seed=0, device="cpu")
        model.learn(total_timesteps=120)
        assert model.num_timesteps == 120 and model.replay_buffer.size() == 120
        action, _ = model.predict(made.reset(seed=0)[0], deterministic=True)
        assert made.action_space.contains(action)
    finally:
        made.close()
