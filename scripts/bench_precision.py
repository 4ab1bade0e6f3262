"""Learning quality of the learner's precisions: fp32 against bf16 matmuls on a gymnasium task nobody here wrote.

Our SAC (paper settings: 2x256, Adam 3e-4, batch 256, gamma 0.99, tau 0.005, 1000 uniform warm-up steps, one
update per step, target entropy -|A|) on ``--env`` (default InvertedPendulum-v5, MuJoCo; needs ``pip install
mujoco imageio``; Pendulum-v1 needs nothing), ``--seeds`` seeds per precision, evaluated with 5 deterministic
episodes at each checkpoint. Prints per checkpoint the mean return and seed sd of each precision, their
difference over the pooled sd, and each run's updates per second (one torch thread per run, two runs at once).

    .venv/bin/python scripts/bench_precision.py --seeds 3 --checkpoints 5000,10000,15000
    .venv/bin/python scripts/bench_precision.py --env Pendulum-v1 --checkpoints 5000,10000,20000
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

LEARNING_STARTS = 1000


def run(
    env: str, precision: str, seed: int, checkpoints: tuple[int, ...]
) -> tuple[list[float], float, float]:
    import torch

    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.gym_trainer import train_gymnasium

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    res = train_gymnasium(env, max(checkpoints), seed, SACConfig(learning_starts=LEARNING_STARTS),
                          eval_at=checkpoints, eval_episodes=5, precision=precision)  # type: ignore[arg-type]  # fmt: skip
    wall = time.perf_counter() - t0
    by_step = {e.env_steps: e.mean_return for e in res.evals}
    per_update = [m["update_time_s"] for m in res.episode_metrics if math.isfinite(m["update_time_s"])]
    return [by_step[c] for c in checkpoints], wall, 1.0 / statistics.median(per_update)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--checkpoints", default="5000,10000,15000")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    checkpoints = tuple(int(c) for c in args.checkpoints.split(","))
    results: dict[tuple[str, int], tuple[list[float], float, float]] = {}
    with ProcessPoolExecutor(args.workers) as pool:
        jobs = {
            pool.submit(run, args.env, precision, seed, checkpoints): (precision, seed)
            for seed in range(args.seeds)
            for precision in ("fp32", "bf16")
        }
        for job in as_completed(jobs):
            results[jobs[job]] = job.result()
            precision, seed = jobs[job]
            returns, wall, rate = results[jobs[job]]
            print(f"{precision} seed {seed}: {[round(r, 1) for r in returns]} in {wall:.0f} s, {rate:.1f} updates/s",
                  flush=True)  # fmt: skip
    print(
        f"\n{args.env}, our SAC, paper settings, {args.seeds} seeds; mean return of 5 deterministic episodes"
    )
    print(
        f"{'steps':>7} | {'fp32 mean (sd)':>16} | {'bf16 mean (sd)':>16} | {'diff / pooled sd':>16} | per seed fp32/bf16"
    )
    for k, c in enumerate(checkpoints):
        a = [results[("fp32", s)][0][k] for s in range(args.seeds)]
        b = [results[("bf16", s)][0][k] for s in range(args.seeds)]
        sd_a, sd_b = (statistics.stdev(x) if len(x) > 1 else 0.0 for x in (a, b))
        pooled = math.sqrt((sd_a**2 + sd_b**2) / 2)
        diff = (statistics.mean(b) - statistics.mean(a)) / pooled if pooled > 0 else float("nan")
        per_seed = ", ".join(f"{x:.0f}/{y:.0f}" for x, y in zip(a, b, strict=True))
        print(f"{c:>7} | {statistics.mean(a):>8.1f} ({sd_a:>5.1f}) | {statistics.mean(b):>8.1f} ({sd_b:>5.1f}) | "
              f"{diff:>+16.2f} | {per_seed}")  # fmt: skip
    for precision in ("fp32", "bf16"):
        rates = [results[(precision, s)][2] for s in range(args.seeds)]
        walls = [results[(precision, s)][1] for s in range(args.seeds)]
        print(f"{precision}: updates/s median {statistics.median(rates):.1f} (two runs sharing the 2 cores), "
              f"wall per run median {statistics.median(walls):.0f} s")  # fmt: skip


if __name__ == "__main__":
    main()
