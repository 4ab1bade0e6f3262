"""The MDP's reward and termination (the paper's, with the forward term as a velocity), as pure functions of
poses, actions and motor angles.

Reward of transition t (action a_t taken in s_t, leading to s_{t+1})::

    r_t = w1 v_t − w2 |ä_t| − w3 |roll_{t+1}| − w4 Σ_{i∈front} max(q̄ − q_i, 0) − w5 Σ_{m} (e_m / margin)²

* v_t = clip((x_{t+1} − x_t) / Δt, ±forward_clip_m_s): forward speed along the world x axis from mocap, m/s,
  with Δt = 1/policy_hz (the learner interpolates poses to step times). With ``forward = "displacement"`` the
  term is w1 · v_t · Δt, the paper's literal w1 (x_{t+1} − x_t) in m per step (see RewardConfig for why the
  velocity is the default).
* ä_t = a_t − 2 a_{t−1} + a_{t−2} (finite differences of the last three raw actions; actions before the episode
  are zeros = the nominal pose it starts from); |·| is ``RewardConfig.accel_norm`` (default the mean absolute
  value, as the reference env).
* roll and q_i are measured in s_{t+1}. q_i of the front legs FL, FR is −swing_i by default (in this leg model
  positive swing moves the toe backward, under the body; the paper penalises the front legs folding under) or
  +swing_i with ``front_angle = "swing"``.
* e_m is how far motor m's measured angle in s_{t+1} lies outside the joint limits ``[joint_min_rad,
  joint_max_rad]`` (0 inside), and ``margin`` the watchdog's ``joint_margin_rad``: the cost is w5 per motor at the
  angle where the ``joint_limit`` watchdog ends the episode, and grows smoothly from the limit to there. Not in the
  paper: with motors this soft (kp 2.58 N·m/rad) a leg swings far past its command, and without it the only
  signal of a limit is the terminal trip itself (README "The MDP": the joint-limit cost).

Termination: an episode ends with ``terminated`` when a terminal ReasonCode tripped (a fall), with ``truncated``
at the time limit or on any other trip (see safety.reasons).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.config import RewardConfig, RobotConfig, SafetyConfig
from minitaur_hil.robot.legs import FRONT_LEGS, LegModel
from minitaur_hil.safety.reasons import ReasonCode

__all__ = [
    "JointBand",
    "RewardTerms",
    "accel_penalty",
    "episode_outcome",
    "episode_reward_terms",
    "episode_rewards",
    "fall_reason",
    "forward_term",
    "front_leg_penalty",
    "joint_limit_penalty",
    "step_reward",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RewardTerms:
    """The weighted terms of one step's reward; ``total = forward − accel − roll − front − joint``."""

    forward: float
    accel: float
    roll: float
    front: float
    joint: float = 0.0

    @property
    def total(self) -> float:
        return self.forward - self.accel - self.roll - self.front - self.joint


@dataclass(frozen=True, slots=True)
class JointBand:
    """Where the joint-limit cost starts on each side (rad) and where the watchdog trips (rad): the cost is
    0 inside [low, high] and grows as the square of the way to the trip angle, 1 per motor there.

    The band starts at the edge of what the action mapping can command (nominal extension ± extension and
    swing scale, inside the joint limits), not at the joint limits: on these soft motors a measured angle past
    the commandable range is a leg pushed there by the load, and the trips of trained policies came that way:
    36 of 39 with the command well inside the range, the motor pulling back at 1.3–5.7 N·m as the ground and the
    body carried the leg past the limit over the last few steps (``scripts/joint_limit_trips.py``, README
    "Results"). A cost from the joint limits alone came 1–2 steps before the trip, too late to act on.
    """

    low: float
    high: float
    trip_low: float
    trip_high: float

    @classmethod
    def for_robot(cls, config: RobotConfig) -> JointBand:
        legs, margin = config.legs, config.safety.joint_margin_rad
        reach = legs.extension_scale_rad + legs.swing_scale_rad
        low = min(max(legs.nominal_extension_rad - reach, legs.joint_min_rad), legs.joint_max_rad)
        high = max(min(legs.nominal_extension_rad + reach, legs.joint_max_rad), legs.joint_min_rad)
        return cls(low, high, legs.joint_min_rad - margin, legs.joint_max_rad + margin)


def joint_limit_penalty(motor_angles: FloatArray, band: JointBand) -> FloatArray:
    """Σ over motors of (distance outside [low, high] / its distance to the trip)²: 0 inside, 1 per motor at
    the trip angle (and more past it).

    Works on one step (8,) or an episode (T, 8); a NaN angle (a missed reply) costs nothing.
    """
    q = np.asarray(motor_angles, dtype=np.float64)
    above = np.maximum(q - band.high, 0.0) / max(band.trip_high - band.high, 1e-6)
    below = np.maximum(band.low - q, 0.0) / max(band.low - band.trip_low, 1e-6)
    cost = np.where(np.isfinite(q), above**2 + below**2, 0.0)
    return np.asarray(np.sum(cost, axis=-1))


def _norm(values: FloatArray, norm: str) -> FloatArray:
    """Row-wise norm of the last axis."""
    if norm == "mean_abs":
        return np.asarray(np.mean(np.abs(values), axis=-1))
    if norm == "sum_abs":
        return np.asarray(np.sum(np.abs(values), axis=-1))
    if norm == "l2":
        return np.asarray(np.linalg.norm(values, axis=-1))
    raise ValueError(f"unknown accel norm {norm!r}")


def accel_penalty(a_t: FloatArray, a_prev: FloatArray, a_prev2: FloatArray, norm: str = "mean_abs") -> float:
    """|a_t − 2 a_{t−1} + a_{t−2}| in the given norm (unweighted)."""
    second_difference = np.asarray(a_t) - 2.0 * np.asarray(a_prev) + np.asarray(a_prev2)
    return float(_norm(second_difference, norm))


def front_leg_penalty(
    motor_angles: FloatArray, threshold_rad: float, front_angle: str = "neg_swing"
) -> float:
    """Σ over the front legs of max(q̄ − q_i, 0) (unweighted)."""
    swing, _ = LegModel.motor_angles_to_leg_pose(motor_angles)
    q = -swing if front_angle == "neg_swing" else swing
    return float(sum(max(threshold_rad - q[i], 0.0) for i in FRONT_LEGS))


def forward_term(config: RewardConfig, dx: FloatArray | float, policy_dt_s: float) -> FloatArray:
    """w1 times the clipped forward speed (velocity form) or the displacement it implies (the paper's form)."""
    speed = np.clip(
        np.asarray(dx, dtype=np.float64) / policy_dt_s, -config.forward_clip_m_s, config.forward_clip_m_s
    )
    per_step = speed if config.forward == "velocity" else speed * policy_dt_s
    return np.asarray(config.w_forward * per_step)


def step_reward(
    config: RewardConfig,
    *,
    policy_dt_s: float,
    x_next: float,
    x_prev: float,
    actions: tuple[FloatArray, FloatArray, FloatArray],
    roll: float,
    motor_angles: FloatArray,
    joint_band: JointBand | None = None,
) -> RewardTerms:
    """The reward terms of one transition. ``actions`` is (a_t, a_{t−1}, a_{t−2}); ``policy_dt_s`` = 1/policy_hz;
    ``joint_band`` (:meth:`JointBand.for_robot`) enables the joint-limit term (without it, it is 0)."""
    joint = 0.0
    if joint_band is not None and config.w_joint_limit:
        joint = config.w_joint_limit * float(joint_limit_penalty(motor_angles, joint_band))
    return RewardTerms(
        forward=float(forward_term(config, x_next - x_prev, policy_dt_s)),
        accel=config.w_accel * accel_penalty(*actions, norm=config.accel_norm),
        roll=config.w_roll * abs(roll),
        front=config.w_front
        * front_leg_penalty(motor_angles, config.front_threshold_rad, config.front_angle),
        joint=joint,
    )


def episode_reward_terms(
    config: RewardConfig,
    x: FloatArray,
    actions: FloatArray,
    roll: FloatArray,
    motor_angles: FloatArray,
    *,
    policy_dt_s: float,
    joint_band: JointBand | None = None,
) -> dict[str, FloatArray]:
    """The weighted terms of every step of one episode of T steps: ``forward``, ``accel``, ``roll``, ``front``,
    ``joint`` (each (T,); the reward is forward − accel − roll − front − joint). ``policy_dt_s`` = 1/policy_hz;
    ``joint_band`` enables the joint-limit term (without it, it is 0).

    :param x: (T+1,) base x at the step times 0..T (x[t+1] − x[t] is step t's progress).
    :param actions: (T, 8) raw actions a_0..a_{T−1}.
    :param roll: (T,) roll in s_1..s_T.
    :param motor_angles: (T, 8) measured motor angles in s_1..s_T.
    """
    x = np.asarray(x, dtype=np.float64)
    acts = np.asarray(actions, dtype=np.float64)
    steps = acts.shape[0]
    if x.shape != (steps + 1,) or np.shape(roll) != (steps,) or np.shape(motor_angles) != (steps, 8):
        raise ValueError(
            f"episode_rewards: shapes x {x.shape}, actions {acts.shape}, roll {np.shape(roll)}, "
            f"motor_angles {np.shape(motor_angles)} do not describe one episode of {steps} steps"
        )
    padded = np.vstack([np.zeros((2, acts.shape[1])), acts])
    second_difference = padded[2:] - 2.0 * padded[1:-1] + padded[:-2]
    m = np.asarray(motor_angles, dtype=np.float64)
    swing = np.stack(
        [(m[:, 2 * i + 1] - m[:, 2 * i]) / 2.0 * (1.0 if i < 2 else -1.0) for i in range(4)], axis=1
    )
    q = -swing if config.front_angle == "neg_swing" else swing
    front = sum(np.maximum(config.front_threshold_rad - q[:, i], 0.0) for i in FRONT_LEGS)
    return {
        "forward": forward_term(config, np.diff(x), policy_dt_s),
        "accel": config.w_accel * _norm(second_difference, config.accel_norm),
        "roll": config.w_roll * np.abs(np.asarray(roll, dtype=np.float64)),
        "front": config.w_front * np.asarray(front, dtype=np.float64),
        "joint": (
            config.w_joint_limit * joint_limit_penalty(m, joint_band)
            if joint_band is not None and config.w_joint_limit
            else np.zeros(steps)
        ),
    }


def episode_rewards(
    config: RewardConfig,
    x: FloatArray,
    actions: FloatArray,
    roll: FloatArray,
    motor_angles: FloatArray,
    *,
    policy_dt_s: float,
    joint_band: JointBand | None = None,
) -> FloatArray:
    """Vectorised rewards of a whole episode of T steps, for the learner (arguments as
    :func:`episode_reward_terms`)."""
    terms = episode_reward_terms(
        config, x, actions, roll, motor_angles, policy_dt_s=policy_dt_s, joint_band=joint_band
    )
    return np.asarray(
        terms["forward"] - terms["accel"] - terms["roll"] - terms["front"] - terms["joint"], dtype=np.float64
    )


def fall_reason(roll: float, pitch: float, base_z: float | None, config: SafetyConfig) -> ReasonCode | None:
    """The fall criterion: tilt beyond the fall limits (IMU), or a mocap base height below the minimum."""
    if abs(roll) > config.fall_roll_rad or abs(pitch) > config.fall_pitch_rad:
        return ReasonCode.FALL_TILT
    if base_z is not None and base_z < config.min_base_height_m:
        return ReasonCode.FALL_HEIGHT
    return None


def episode_outcome(reason: ReasonCode) -> tuple[bool, bool]:
    """(terminated, truncated) for the reason an episode ended; exactly one of them is True."""
    terminated = reason.terminal
    return terminated, not terminated
