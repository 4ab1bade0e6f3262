"""Learning quality against Stable-Baselines3: Pendulum-v1 mean return at 5k, 10k and 20k env steps.

Both learners use the same settings: 2x256 ReLU MLPs, Adam 3e-4 for policy, critics and temperature, batch 256,
gamma 0.99, tau 0.005, replay 1e6, 1000 uniform-random warm-up steps, one update per env step, alpha learnt
from 1.0 with target entropy -|A|. Each checkpoint is evaluated with 5 deterministic episodes on the same
evaluation seeds. Runs go to a process pool (one torch thread each) so that the 2*seeds runs share the cores.

    .venv/bin/python scripts/bench_sac.py                          # 3 seeds, 5k/10k/20k (long on 2 cores)
    .venv/bin/python scripts/bench_sac.py --checkpoints 5000,10000  # the reduced run
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

ENV = "Pendulum-v1"
EVAL_EPISODES = 5
LEARNING_STARTS = 1000


def eval_seed(seed: int) -> int:
    return seed + 1_000_000  # the same evaluation seeds as minitaur_hil.rl.gym_trainer


def run_ours(seed: int, checkpoints: tuple[int, ...]) -> tuple[list[float], float]:
    import torch

    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.gym_trainer import train_gymnasium

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    res = train_gymnasium(
        ENV,
        max(checkpoints),
        seed,
        SACConfig(learning_starts=LEARNING_STARTS),
        eval_at=checkpoints,
        eval_episodes=EVAL_EPISODES,
    )
    by_step = {e.env_steps: e.mean_return for e in res.evals}
    return [by_step[c] for c in checkpoints], time.perf_counter() - t0


def run_sb3(seed: int, checkpoints: tuple[int, ...]) -> tuple[list[float], float]:
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    env = gym.make(ENV)
    eval_env = gym.make(ENV)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        learning_starts=LEARNING_STARTS,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs={"net_arch": [256, 256]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    out = []
    done_steps = 0
    for c in checkpoints:
        model.learn(total_timesteps=c - done_steps, reset_num_timesteps=done_steps == 0)
        done_steps = c
        returns = []
        for k in range(EVAL_EPISODES):
            obs, _ = eval_env.reset(seed=eval_seed(seed) + k)
            total, done = 0.0, False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = eval_env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            returns.append(total)
        out.append(float(np.mean(returns)))
    return out, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per learner (default 3)")
    parser.add_argument(
        "--checkpoints",
        default="5000,10000,20000",
        help="env steps to evaluate at (default 5000,10000,20000)",
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel runs (default 2, one per core)")
    args = parser.parse_args()
    checkpoints = tuple(int(c) for c in args.checkpoints.split(","))
    jobs = [(name, seed) for seed in range(args.seeds) for name in ("ours", "sb3")]
    funcs = {"ours": run_ours, "sb3": run_sb3}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {pool.submit(funcs[job[0]], job[1], checkpoints): job for job in jobs}
        results = {}
        for fut in as_completed(futures):
            job = futures[fut]
            results[job] = fut.result()
            returns, wall = results[job]
            print(
                f"done {job[0]} seed {job[1]}: {[round(r, 1) for r in returns]} in {wall:.0f} s", flush=True
            )
    print(f"{ENV}: mean return of {EVAL_EPISODES} deterministic episodes; mean ± std over {args.seeds} seeds")
    header = (
        f"{'learner':<8}" + "".join(f"{f'{c / 1000:g}k steps':>18}" for c in checkpoints) + f"{'s/run':>8}"
    )
    print(header)
    print("-" * len(header))
    for name in ("ours", "sb3"):
        row = f"{name:<8}"
        for i in range(len(checkpoints)):
            vals = [results[(name, s)][0][i] for s in range(args.seeds)]
            sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
            row += f"{statistics.mean(vals):>10.1f} ± {sd:>5.1f}"
        row += f"{statistics.mean(results[(name, s)][1] for s in range(args.seeds)):>8.0f}"
        print(row)
    for name in ("ours", "sb3"):
        for s in range(args.seeds):
            print(f"raw {name} seed {s}: {[round(v, 1) for v in results[(name, s)][0]]}")
    print(f"total wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
