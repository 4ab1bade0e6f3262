"""Benchmark: a peer's SAC learns on the Gymnasium env of the emulated robot (issue 26.4).

Trains Stable-Baselines3's SAC, as shipped, on ``minitaur_hil/Minitaur-v0`` (the product's path and MDP) with
the paper's settings, the same as `train`'s defaults: two hidden layers of 256, Adam 3e-4, batch 256, γ 0.99,
τ 0.005, one gradient step per environment step after 1000 random ones, automatic temperature with target
entropy −|A| starting at α 1. Then evaluates the deterministic policy exactly as `evaluate` does (10 episodes
from start poses ±0.05 rad drawn from the emulator seed, past the smoothing schedule) and prints its report
as JSON, next to which `evaluate --policy RUN/policy/steps_0040000.npz --episodes 10 --json` gives ours at the
same step count and seed.

    python scripts/sb3_minitaur.py --steps 40000 --seed 0 --out runs/sb3-s0.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--out", type=Path, required=True, help="the evaluation report (JSON)")
    args = parser.parse_args()

    import gymnasium
    import torch
    from stable_baselines3 import SAC

    from minitaur_hil.cli.evaluate import START_JITTER_RAD
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.evaluation import run_policies
    from minitaur_hil.logs.codec import finite_only

    torch.set_num_threads(1)
    env = gymnasium.make("minitaur_hil.gym_env:minitaur_hil/Minitaur-v0")
    model = SAC(
        "MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=1000, batch_size=256,
        tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto", target_entropy="auto",
        policy_kwargs={"net_arch": [256, 256]}, seed=args.seed, device="cpu", verbose=0,
    )  # fmt: skip
    start = time.monotonic()
    model.learn(total_timesteps=args.steps)
    train_s = time.monotonic() - start
    env.close()

    def policy(policy_input: np.ndarray) -> np.ndarray:
        action, _ = model.predict(policy_input.astype(np.float32), deterministic=True)
        return np.asarray(action, dtype=np.float64)

    config = load_robot_config(None)
    config = config.model_copy(update={"emulator": config.emulator.model_copy(update={"seed": args.seed})})
    (report,) = run_policies(
        config, [(f"sb3-sac-seed{args.seed}", args.steps, policy)], args.episodes, auto_reset=True,
        say=lambda _: None, emulator_options={"start_jitter_rad": START_JITTER_RAD},
    )  # fmt: skip
    doc = {**report.to_dict(), "train_wall_s": train_s}
    args.out.write_text(json.dumps(finite_only(doc), indent=2, allow_nan=False) + "\n")
    print(f"SB3 SAC seed {args.seed}, {args.steps} steps in {train_s / 60:.1f} min: "
          f"{report.mean('upright_speed_m_s'):.3f} m/s upright, ends {report.end_reasons}")  # fmt: skip


if __name__ == "__main__":
    main()
