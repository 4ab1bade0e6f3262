"""Gradient updates per second of our SAC learner against Stable-Baselines3's SAC, measured in the same run.

Setting (issue 6): observation 112, action 8, batch 256, 2x256 MLPs, Adam 3e-4; one update = critics + policy +
temperature + Polyak. Both learners sample from a buffer pre-filled with 100k random transitions. The two
implementations alternate within each repetition so that load from other processes hits both alike; the table
gives the median over repetitions and the ratio ours / SB3 of those medians (and the median of per-repetition
ratios, which is less sensitive to a noisy neighbour).

    .venv/bin/python scripts/bench_learner.py                  # 1 and 2 threads, cuda too when present
    .venv/bin/python scripts/bench_learner.py --reps 7 --updates 300 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

OBS, ACT, BATCH, FILL = 112, 8, 256, 100_000


def make_ours(device: str) -> Callable[[int], None]:
    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.replay import ReplayBuffer
    from minitaur_hil.rl.sac import SACAgent

    rng = np.random.default_rng(0)
    buf = ReplayBuffer(FILL, OBS, ACT, seed=0)
    t = FILL
    buf.add_episode(
        rng.normal(size=(t, OBS)),
        rng.uniform(-1, 1, (t, ACT)),
        rng.normal(size=t),
        rng.normal(size=(t, OBS)),
        np.zeros(t, bool),
        np.r_[np.zeros(t - 1, bool), True],
    )
    agent = SACAgent(OBS, ACT, SACConfig(batch_size=BATCH), device=device, seed=0)

    def run(n: int) -> None:
        for _ in range(n):
            agent.update(buf.sample(BATCH))
        if agent.device.type == "cuda":
            torch.cuda.synchronize()

    return run


def make_sb3(device: str) -> Callable[[int], None]:
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    class Box112(gym.Env[np.ndarray, np.ndarray]):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)

        def reset(
            self, *, seed: int | None = None, options: dict[str, object] | None = None
        ) -> tuple[np.ndarray, dict[str, object]]:
            return np.zeros(OBS, np.float32), {}

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, object]]:
            return np.zeros(OBS, np.float32), 0.0, False, False, {}

    model = SAC(
        "MlpPolicy",
        Box112(),
        buffer_size=FILL,
        batch_size=BATCH,
        learning_starts=0,
        policy_kwargs={"net_arch": [256, 256]},
        device=device,
        seed=0,
        verbose=0,
    )
    model.set_logger(configure(None, [""]))
    rb = model.replay_buffer
    assert rb is not None
    rng = np.random.default_rng(0)
    rb.observations[:] = rng.normal(size=rb.observations.shape).astype(np.float32)
    rb.next_observations[:] = rng.normal(size=rb.next_observations.shape).astype(np.float32)
    rb.actions[:] = rng.uniform(-1, 1, size=rb.actions.shape).astype(np.float32)
    rb.rewards[:] = rng.normal(size=rb.rewards.shape).astype(np.float32)
    rb.full = True

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=BATCH)
        if device == "cuda":
            torch.cuda.synchronize()

    return run


def measure(run: Callable[[int], None], updates: int) -> float:
    t0 = time.perf_counter()
    run(updates)
    return updates / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reps", type=int, default=5, help="repetitions per setting (default 5)")
    parser.add_argument("--updates", type=int, default=300, help="updates per repetition (default 300)")
    parser.add_argument("--warmup", type=int, default=200, help="warm-up updates before timing (default 200)")
    parser.add_argument("--threads", default="1,2", help="CPU thread counts, comma separated (default 1,2)")
    parser.add_argument("--no-cuda", action="store_true", help="skip the cuda rows even when cuda is present")
    args = parser.parse_args()
    settings = [("cpu", int(t)) for t in args.threads.split(",")]
    if torch.cuda.is_available() and not args.no_cuda:
        settings.append(("cuda", 1))
    rows = []
    for device, threads in settings:
        torch.set_num_threads(threads)
        impls = {"ours": make_ours(device), "sb3": make_sb3(device)}
        for run in impls.values():
            run(args.warmup)
        rates: dict[str, list[float]] = {name: [] for name in impls}
        for rep in range(args.reps):
            order = list(impls) if rep % 2 == 0 else list(reversed(impls))
            for name in order:
                rates[name].append(measure(impls[name], args.updates))
        med = {k: statistics.median(v) for k, v in rates.items()}
        per_rep = statistics.median(o / s for o, s in zip(rates["ours"], rates["sb3"], strict=True))
        rows.append((device, threads, med["ours"], med["sb3"], med["ours"] / med["sb3"], per_rep, rates))
    print(f"SAC update throughput: obs {OBS}, act {ACT}, batch {BATCH}, 2x256, torch {torch.__version__}")
    header = (
        f"{'device':<6} {'threads':>7} {'ours upd/s':>11} {'SB3 upd/s':>10} {'ratio':>6} {'ratio/rep':>9}"
    )
    print(header)
    print("-" * len(header))
    for device, threads, ours, sb3, ratio, per_rep, _ in rows:
        print(f"{device:<6} {threads:>7} {ours:>11.1f} {sb3:>10.1f} {ratio:>6.2f} {per_rep:>9.2f}")
    for device, threads, *_, rates in rows:
        raw = {k: [round(x) for x in v] for k, v in rates.items()}
        print(f"raw {device}/{threads}: {raw}")


if __name__ == "__main__":
    main()
