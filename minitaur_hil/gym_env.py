"""The emulated Minitaur as a Gymnasium env, through the product's own path.

Each step goes where `train`'s do: the policy's action through the action mapping and command shaping (the
smoothing schedule of the first episodes included), MIT-mode CAN frames to the emulated motors, the motors' and
IMU's replies, mocap poses over NatNet (in the lockstep emulator: the same pose samples without the socket),
the safety watchdogs and the SafeStop at the end of every episode. What the env returns is what the learner
gets:

* observation: the 112-d policy input (the 12-d observation with its history, ``robot.observation``);
* action: 8 values in [−1, 1] (swing and extension of the four legs, ``robot.legs``);
* reward: the product's reward (``robot.mdp``: forward speed from mocap, action acceleration, roll, folded
  front legs, the joint-limit cost), unscaled; computed online from the latest pose, where the learner of
  `train` recomputes it from poses interpolated to the step times (the two agree to the mocap's jitter);
* terminated on a fall or a joint limit, truncated at the time limit or any other watchdog (``safety.reasons``).

Registered as ``minitaur_hil/Minitaur-v0`` when this module is imported. Gymnasium 1.x has no entry-point
plugins any more (1.0 removed ``load_plugin_envs``), so either import it or name the module in the id, which
Gymnasium imports for you::

    env = gymnasium.make("minitaur_hil.gym_env:minitaur_hil/Minitaur-v0")

Options: ``robot_file`` (a robot TOML in emulator mode; None: the built-in emulator), ``emulator`` (overrides of
the emulator's settings, e.g. ``{"randomization": True, "terrain": "slope:5"}``), ``max_steps`` (the episode's
time limit; default the robot file's, 500), ``smoothing`` (False: the policy's actions reach the motors as they
are from the first episode, as `evaluate` runs). The control loop runs in a thread of its own that waits for each
action; the lockstep emulator's physics waits with it, so a slow agent changes nothing in what it sees.
"""

from __future__ import annotations

import math
import queue
import threading
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from minitaur_hil.config import RobotConfig, load_robot_config
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.opened_robot import OpenedRobot, open_robot
from minitaur_hil.control.records import EpisodeResult
from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM

__all__ = ["ENV_ID", "MinitaurEnv"]

ENV_ID = "minitaur_hil/Minitaur-v0"
#: How long the env waits for the control loop (a stand-up, a physics step), s: far past anything normal.
LOOP_TIMEOUT_S = 120.0


class _AbandonedError(Exception):
    """Raised inside the loop's policy call when the env resets or closes mid-episode: the loop SafeStops."""


class MinitaurEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's own class attribute

    def __init__(
        self,
        robot_file: str | Path | None = None,
        emulator: dict[str, Any] | None = None,
        max_steps: int | None = None,
        smoothing: bool = True,
    ) -> None:
        config = load_robot_config(robot_file)
        if not config.is_emulated:
            raise ValueError(
                f"{robot_file}: the Gymnasium env runs the emulator only (mode = 'emulator'); a real robot needs "
                "its operator between episodes: use `minitaur-hil train --robot`"
            )
        self.config: RobotConfig = config
        self.max_steps = max_steps if max_steps is not None else config.episode.max_steps
        self.smoothing = smoothing
        self.observation_space = spaces.Box(-np.inf, np.inf, (INPUT_DIM,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self._robot: OpenedRobot = open_robot(config, emulator_options=dict(emulator or {}))
        self._loop = ControlLoop(config, self._robot.io, self._robot.clock)
        self._episode = 0 if smoothing else config.legs.smoothing_episodes
        self._actions: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=1)
        self._events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._last_obs = np.zeros(INPUT_DIM, np.float32)
        #: The last finished episode's result (end reason, SafeStop report, timing), for whoever wants more.
        self.last_result: EpisodeResult | None = None

    # -- the loop's side ----------------------------------------------------------------------------------
    def _policy(self, policy_input: np.ndarray) -> np.ndarray:
        self._events.put(("obs", np.asarray(policy_input, dtype=np.float32).copy()))
        action = self._actions.get()
        if action is None:
            raise _AbandonedError
        return action

    def _run(self, index: int) -> None:
        try:
            result = self._loop.run_episode(self._policy, max_steps=self.max_steps, episode_index=index)
        except _AbandonedError:
            self._events.put(("abandoned", None))
        except BaseException as exc:  # noqa: BLE001 - handed to the env's caller, never lost in the thread
            self._events.put(("error", exc))
        else:
            self._events.put(("end", result))

    def _next_event(self) -> tuple[str, Any]:
        try:
            kind, value = self._events.get(timeout=LOOP_TIMEOUT_S)
        except queue.Empty:
            raise RuntimeError(f"the control loop gave no step within {LOOP_TIMEOUT_S:.0f} s") from None
        if kind == "error":
            raise RuntimeError(f"the control loop stopped: {value}") from value
        return kind, value

    def _abandon(self) -> None:
        """End an episode still running (SafeStop included) and wait for its thread."""
        if self._thread is None:
            return
        if self._thread.is_alive():
            self._actions.put(None)
            while True:
                kind, _ = self._next_event()
                if kind in ("abandoned", "end"):
                    break
            self._thread.join(LOOP_TIMEOUT_S)
        self._thread = None
        for stale in (self._actions, self._events):  # an abandon that raced the episode's own end
            while not stale.empty():
                stale.get_nowait()

    # -- gymnasium's side ---------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._abandon()
        emulator = self._robot.emulator
        assert emulator is not None  # checked in __init__
        if seed is not None:
            emulator.reseed(seed)
        for _ in range(3):  # a stand-up that trips (rare: a start pose that falls) gets a fresh start
            self._robot.reset_robot()
            self._thread = threading.Thread(
                target=self._run, args=(self._episode,), name="minitaur-env-loop", daemon=True
            )
            self._episode += 1
            self._thread.start()
            kind, value = self._next_event()
            if kind == "obs":
                self._last_obs = value
                return value, {"episode": self._episode - 1}
            self._thread.join(LOOP_TIMEOUT_S)
            self._thread = None
            self.last_result = value
        raise RuntimeError(
            f"the robot did not stand up in 3 tries: {self.last_result and self.last_result.reason}"
        )

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._thread is None:
            raise RuntimeError("step() before reset(), or after the episode ended: call reset()")
        self._actions.put(np.asarray(action, dtype=np.float64).reshape(ACT_DIM))
        kind, value = self._next_event()
        if kind == "obs":
            self._last_obs = value
            return value, self._reward(), False, False, {}
        # The episode ended: its last state and the reward into it come from the result.
        result: EpisodeResult = value
        self._thread.join(LOOP_TIMEOUT_S)
        self._thread = None
        self.last_result = result
        obs = result.policy_inputs[-1].astype(np.float32) if len(result.policy_inputs) else self._last_obs
        info = {"end_reason": result.reason.value, "steps": result.steps}
        return obs, self._reward(), bool(result.terminated), bool(result.truncated), info

    def _reward(self) -> float:
        terms = self._loop.last_reward
        if terms is None:
            return 0.0
        forward = terms.forward if math.isfinite(terms.forward) else 0.0  # no fresh pose: no progress counted
        return _finite(forward - terms.accel - terms.roll - terms.front - terms.joint)

    def close(self) -> None:
        try:
            self._abandon()
        finally:
            self._robot.close()


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=f"{__name__}:MinitaurEnv")
