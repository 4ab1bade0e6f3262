"""Train SAC on any gymnasium continuous-control environment with the same agent and replay as the robot.

This checks the algorithm on tasks nobody here wrote (``minitaur-hil train --env gymnasium:Pendulum-v1``).
Two schedules: ``"step"`` (an update after every environment step, SB3's default ``train_freq=1``) and
``"episode"`` (after each episode as many updates as steps were collected, the robot's schedule, Algorithm 1);
both times ``cfg.utd_ratio``. Each episode is reset with ``seed + episode index`` so that a run resumed from
its checkpoint (written between episodes) continues exactly as the uninterrupted run would.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from minitaur_hil.rl.checkpoint import load_checkpoint, save_checkpoint
from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.cpu_tuning import learner_threads
from minitaur_hil.rl.replay import ReplayBuffer
from minitaur_hil.rl.sac import METRIC_KEYS, Precision, SACAgent

Schedule = Literal["step", "episode"]
MetricsSink = Callable[[str, Mapping[str, float]], None]


@dataclass(frozen=True)
class EvalResult:
    """Deterministic-policy evaluation after ``env_steps`` training steps."""

    env_steps: int
    mean_return: float
    std_return: float
    returns: list[float]


@dataclass
class TrainResult:
    """What a training run produced."""

    agent: SACAgent
    evals: list[EvalResult]
    episode_metrics: list[dict[str, float]]
    update_metrics: list[dict[str, float]] = field(default_factory=list)
    env_steps: int = 0
    updates: int = 0
    wall_time_s: float = 0.0

    @property
    def final_eval(self) -> EvalResult | None:
        return self.evals[-1] if self.evals else None


def _env_id(env_id: str) -> str:
    return env_id.removeprefix("gymnasium:")


class _ActionScaler:
    """Maps the agent's [-1, 1] actions to a Box's bounds."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("the action space must be bounded")
        self.low, self.high = low.astype(np.float64), high.astype(np.float64)

    def __call__(self, a: np.ndarray) -> np.ndarray:
        return self.low + 0.5 * (np.asarray(a, dtype=np.float64) + 1.0) * (self.high - self.low)


def _keep_rows(path: Path, key: str, below: int) -> None:
    """Rewrite a CSV file with only the rows whose ``key`` column is below ``below``."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames or []
        rows = [row for row in reader if row.get(key) and float(row[key]) < below]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def evaluate(agent: SACAgent, env: Any, episodes: int, seed: int, scale: _ActionScaler) -> list[float]:
    """Returns of ``episodes`` deterministic episodes, reset with seeds seed, seed+1, ..."""
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action = agent.act(np.asarray(obs, dtype=np.float32), deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(scale(action))
            total += float(reward)
            done = bool(terminated or truncated)
        returns.append(total)
    return returns


def train_gymnasium(
    env_id: str,
    total_steps: int,
    seed: int,
    cfg: SACConfig | None = None,
    *,
    schedule: Schedule = "step",
    eval_every: int | None = None,
    eval_at: tuple[int, ...] = (),
    eval_episodes: int = 5,
    stop_at_return: float | None = None,
    device: str = "cpu",
    precision: Precision = "fp32",
    torch_threads: int | None = None,
    run_dir: str | Path | None = None,
    checkpoint_every_episodes: int = 10,
    on_metrics: MetricsSink | None = None,
    keep_update_metrics_every: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    policy_snapshot_steps: int = 0,
    config_hash: str = "",
) -> TrainResult:
    """Train on ``env_id`` ("Pendulum-v1" or "gymnasium:Pendulum-v1") for ``total_steps`` environment steps.

    :param seed: seeds the agent, the replay sampler, the warm-up actions and every episode's reset.
    :param cfg: SAC settings (paper defaults); ``learning_starts`` steps use uniform random actions.
    :param eval_every: evaluate every this many env steps (besides ``eval_at`` and the end of training).
    :param stop_at_return: stop early once an evaluation's mean return reaches this.
    :param torch_threads: CPU threads of the learner (:func:`~minitaur_hil.rl.cpu_tuning.learner_threads`; None leaves
        torch's setting).
    :param run_dir: if set, a checkpoint (agent, RNGs and the replay's contents) is written to
        ``run_dir/checkpoints/latest.pt`` every ``checkpoint_every_episodes`` episodes, per-episode metrics go
        to ``run_dir/metrics.csv``, and an existing checkpoint there is resumed: the run goes on from that
        checkpoint's episode (a simulated task's episodes are cheap to collect again, and seeded by index).
        As a robot run's: ``updates.csv`` (one row per gradient step), ``policy/latest.npz`` (the numpy
        policy, exported with every checkpoint and at the end, its action spec the env's bounds) and
        ``policy/steps_NNNNNNN.npz`` each time the steps pass a multiple of ``policy_snapshot_steps``.
    :param on_metrics: called with ("update" | "episode" | "eval", values) as they happen.
    :param keep_update_metrics_every: keep every k-th update's metrics in the result (0 keeps none).
    """
    import gymnasium as gym

    cfg = cfg if cfg is not None else SACConfig()
    split = learner_threads(torch_threads) if torch_threads is not None else False
    env = gym.make(_env_id(env_id), **dict(env_kwargs or {}))
    eval_env = gym.make(_env_id(env_id), **dict(env_kwargs or {}))
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
        raise TypeError(
            f"{env_id}: SAC needs Box observation and action spaces, got {obs_space}, {act_space}"
        )
    obs_dim = int(np.prod(obs_space.shape))
    act_dim = int(np.prod(act_space.shape))
    scale = _ActionScaler(act_space.low.reshape(-1), act_space.high.reshape(-1))
    agent = SACAgent(obs_dim, act_dim, cfg, device=device, seed=seed, split_update=split, precision=precision)
    root = Path(run_dir) if run_dir is not None else None
    replay = ReplayBuffer(
        cfg.replay_capacity,
        obs_dim,
        act_dim,
        seed=seed + 1,
    )
    warmup_rng = np.random.default_rng(seed + 2)
    counters = {"env_steps": 0, "episodes": 0, "updates": 0}
    ckpt_path = root / "checkpoints" / "latest.pt" if root else None
    if ckpt_path is not None and ckpt_path.exists():
        info = load_checkpoint(ckpt_path, agent, replay=replay)
        counters.update(info.counters)
        warmup_rng.bit_generator.state = info.extra["warmup_rng"]
        if root is not None:  # the episodes and updates past the checkpoint run again: keep their rows once
            _keep_rows(root / "metrics.csv", "episode", counters["episodes"])
            _keep_rows(root / "updates.csv", "update", counters["updates"] + 1)
    result = TrainResult(agent=agent, evals=[], episode_metrics=[])
    eval_points = set(eval_at)
    if eval_every:
        eval_points |= set(range(eval_every, total_steps + 1, eval_every))
    eval_points.add(total_steps)
    t_start = time.perf_counter()
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
    csv_file = (root / "metrics.csv").open("a", newline="") if root else None
    writer: Any = None
    updates_file = (root / "updates.csv").open("a", newline="") if root else None
    updates_writer: Any = None
    if updates_file is not None:
        updates_writer = csv.DictWriter(updates_file, fieldnames=["update", *METRIC_KEYS, "update_time_s"],
                                        extrasaction="ignore")  # fmt: skip
        if updates_file.tell() == 0:
            updates_writer.writeheader()
    obs_spec = {"dim": obs_dim, "env": _env_id(env_id)}
    action_spec = {"dim": act_dim, "low": scale.low.tolist(), "high": scale.high.tolist()}

    def export(path: Path) -> None:
        from minitaur_hil.rl.export import export_policy

        export_policy(agent, path, obs_spec, action_spec, config_hash)

    def emit(kind: str, values: Mapping[str, float]) -> None:
        if on_metrics is not None:
            on_metrics(kind, values)

    def run_updates(n: int, sums: dict[str, float]) -> None:
        for _ in range(n):
            m = agent.update(replay.sample(cfg.batch_size))
            counters["updates"] += 1
            for k, v in m.items():
                if not math.isnan(v):
                    sums[k] = sums.get(k, 0.0) + v
                    sums[f"n_{k}"] = sums.get(f"n_{k}", 0.0) + 1.0
            if updates_writer is not None:
                updates_writer.writerow({"update": counters["updates"], **m})
            if keep_update_metrics_every and counters["updates"] % keep_update_metrics_every == 0:
                result.update_metrics.append({"update": float(counters["updates"]), **m})
            emit("update", m)

    def maybe_eval() -> bool:
        step = counters["env_steps"]
        if step not in eval_points:
            return False
        rets = evaluate(agent, eval_env, eval_episodes, seed + 1_000_000, scale)
        ev = EvalResult(step, float(np.mean(rets)), float(np.std(rets)), rets)
        result.evals.append(ev)
        emit("eval", {"env_steps": float(step), "mean_return": ev.mean_return, "std_return": ev.std_return})
        return stop_at_return is not None and ev.mean_return >= stop_at_return

    try:
        stop = False
        while counters["env_steps"] < total_steps and not stop:
            obs, _ = env.reset(seed=seed + counters["episodes"])
            ep_return, ep_len, done = 0.0, 0, False
            sums: dict[str, float] = {}
            terminated = False
            while not done and counters["env_steps"] < total_steps:
                o = np.asarray(obs, dtype=np.float32).reshape(-1)
                if counters["env_steps"] < cfg.learning_starts:
                    action = warmup_rng.uniform(-1.0, 1.0, size=act_dim).astype(np.float32)
                else:
                    action = agent.act(o)
                obs, reward, terminated, truncated, _ = env.step(scale(action))
                ep_return += float(reward)
                ep_len += 1
                counters["env_steps"] += 1
                if (
                    root is not None
                    and policy_snapshot_steps
                    and counters["env_steps"] % policy_snapshot_steps == 0
                ):
                    export(root / "policy" / f"steps_{counters['env_steps']:07d}.npz")
                at_end = counters["env_steps"] >= total_steps
                done = bool(terminated or truncated)
                # A run cut short by total_steps ends its last episode as a time-limit truncation.
                replay.add(o, action, float(reward), obs, bool(terminated), bool(truncated) or at_end)
                if schedule == "step" and counters["env_steps"] >= cfg.learning_starts:
                    run_updates(cfg.utd_ratio, sums)
                if maybe_eval():
                    stop = True
                    break
            replay.end_episode()
            if schedule == "episode" and counters["env_steps"] >= cfg.learning_starts:
                run_updates(ep_len * cfg.utd_ratio, sums)
            counters["episodes"] += 1
            record: dict[str, float] = {
                "episode": float(counters["episodes"] - 1),  # the episode's index, from 0
                "env_steps": float(counters["env_steps"]),
                "total_steps": float(counters["env_steps"]),  # a robot run's name for it (evaluate, plot)
                "updates": float(counters["updates"]),
                "return": ep_return,
                "length": float(ep_len),
                "terminated": float(terminated),
                "wall_time_s": time.perf_counter() - t_start,
            }
            for k in (*METRIC_KEYS, "update_time_s"):
                n = sums.get(f"n_{k}", 0.0)
                record[k] = sums[k] / n if n else float("nan")
            result.episode_metrics.append(record)
            emit("episode", record)
            if csv_file is not None:
                if writer is None:
                    writer = csv.DictWriter(csv_file, fieldnames=list(record))
                    if csv_file.tell() == 0:
                        writer.writeheader()
                writer.writerow(record)
                csv_file.flush()
            if updates_file is not None:
                updates_file.flush()
            if ckpt_path is not None and counters["episodes"] % checkpoint_every_episodes == 0:
                save_checkpoint(
                    ckpt_path,
                    agent,
                    replay=replay,
                    replay_contents=True,
                    counters=counters,
                    extra={"warmup_rng": warmup_rng.bit_generator.state, "env_id": env_id},
                )
                if root is not None:
                    export(root / "policy" / "latest.npz")
        if root is not None:
            export(root / "policy" / "latest.npz")
    finally:
        agent.close()
        if csv_file is not None:
            csv_file.close()
        if updates_file is not None:
            updates_file.close()
        env.close()
        eval_env.close()
    result.env_steps = counters["env_steps"]
    result.updates = counters["updates"]
    result.wall_time_s = time.perf_counter() - t_start
    return result


def evaluate_policy_file(
    env_id: str, path: str | Path, episodes: int, seed: int, env_kwargs: Mapping[str, Any] | None = None
) -> list[float]:
    """Returns of ``episodes`` episodes of an exported policy (deterministic, rescaled to the env's bounds),
    reset with seeds seed, seed+1, ...: how `evaluate --run-dir` scores a gymnasium run's policies.

    :raises ValueError: a policy file that does not fit the env (the message names both).
    """
    import gymnasium as gym

    from minitaur_hil.rl.numpy_policy import NumpyPolicy

    policy = NumpyPolicy.load(path)
    env = gym.make(_env_id(env_id), **dict(env_kwargs or {}))
    try:
        obs_dim = int(np.prod(env.observation_space.shape or ()))
        if policy.obs_dim != obs_dim:
            raise ValueError(f"policy {path} takes {policy.obs_dim} inputs, {env_id} observes {obs_dim}")
        returns = []
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, done = 0.0, False
            while not done:
                action = policy.env_action(np.asarray(obs, dtype=np.float32).reshape(-1))
                obs, reward, terminated, truncated, _ = env.step(action.reshape(env.action_space.shape or ()))
                total += float(reward)
                done = bool(terminated or truncated)
            returns.append(total)
        return returns
    finally:
        env.close()
