"""Gradient updates per second of our SAC learner against Stable-Baselines3's SAC, measured in the same run.

Setting (issue 6): observation 112, action 8, batch 256, 2x256 MLPs, Adam 3e-4; one update = critics + policy +
temperature + Polyak. Both learners sample from a buffer pre-filled with 100k random transitions. The two
implementations alternate within each repetition so that load from other processes hits both alike; the table
gives the median over repetitions and the ratio ours / SB3 of those medians (and the median of per-repetition
ratios, which is less sensitive to a noisy neighbour).

    .venv/bin/python scripts/bench_learner.py                  # 1 and 2 threads, cuda too when present
    .venv/bin/python scripts/bench_learner.py --reps 7 --updates 300 --threads 2
    .venv/bin/python scripts/bench_learner.py --droq     # adds our learner with DroQ critics (no SB3 twin)
    .venv/bin/python scripts/bench_learner.py --bf16     # adds our learner with bf16 matmuls (and DroQ's)

With ``--bf16`` the table adds ``ours-bf16`` (the same update, precision = "bf16") and its ratio to SB3.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

OBS, ACT, BATCH, FILL = 112, 8, 256, 100_000


def make_ours(
    device: str, split_update: bool, droq: bool = False, precision: str = "fp32"
) -> Callable[[int], None]:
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
    cfg = SACConfig.droq(utd_ratio=1, batch_size=BATCH) if droq else SACConfig(batch_size=BATCH)
    agent = SACAgent(
        OBS, ACT, cfg, device=device, seed=0, tune_allocator=False, split_update=split_update,
        precision=precision,  # type: ignore[arg-type]
    )  # fmt: skip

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


class ChildSB3:
    """SB3 in a child process that never had glibc's malloc thresholds changed ("as shipped")."""

    def __init__(self, device: str, threads: int, warmup: int) -> None:
        cmd = [sys.executable, __file__, "--serve-sb3", device, "--threads", str(threads)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self(warmup)

    def __call__(self, updates: int) -> float:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{updates}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def serve_sb3(device: str, threads: int) -> None:
    torch.set_num_threads(threads)
    run = make_sb3(device)
    for line in sys.stdin:
        print(measure(run, int(line)), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reps", type=int, default=5, help="repetitions per setting (default 5)")
    parser.add_argument("--updates", type=int, default=300, help="updates per repetition (default 300)")
    parser.add_argument("--warmup", type=int, default=200, help="warm-up updates before timing (default 200)")
    parser.add_argument("--threads", default="1,2", help="CPU thread counts, comma separated (default 1,2)")
    parser.add_argument("--no-cuda", action="store_true", help="skip the cuda rows even when cuda is present")
    parser.add_argument(
        "--droq",
        action="store_true",
        help="also time our learner with DroQ critics (dropout 0.01 + layer norm)",
    )
    parser.add_argument(
        "--bf16", action="store_true", help="also time our learner with bf16 matmuls (precision = bf16)"
    )
    parser.add_argument("--serve-sb3", metavar="DEVICE", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_sb3:
        serve_sb3(args.serve_sb3, int(args.threads))
        return
    from minitaur_hil.rl.cpu_tuning import default_malloc, learner_threads, tune_malloc

    settings = [("cpu", int(t)) for t in args.threads.split(",")]
    if torch.cuda.is_available() and not args.no_cuda:
        settings.append(("cuda", 1))
    names: tuple[str, ...] = (
        ("ours", "ours-1pool", "sb3", "sb3+malloc")
        + (("ours-droq",) if args.droq else ())
        + (("ours-bf16",) if args.bf16 else ())
        + (("ours-droq-bf16",) if args.bf16 and args.droq else ())
    )
    rows = []
    for device, threads in settings:
        # "ours" is the learner as `train` runs it with this many threads (learner_threads: from 2 threads the
        # update's two halves run side by side); "ours-1pool" is the same update in one thread with torch's
        # intra-op pool of `threads`, the way SB3 uses them.
        split = learner_threads(threads) if device == "cpu" else False
        impl_fns = {"ours": make_ours(device, split), "ours-1pool": make_ours(device, False)}
        if args.droq:
            impl_fns["ours-droq"] = make_ours(device, split, droq=True)
        if args.bf16:
            impl_fns["ours-bf16"] = make_ours(device, split, precision="bf16")
            if args.droq:
                impl_fns["ours-droq-bf16"] = make_ours(device, split, droq=True, precision="bf16")
        torch.set_num_threads(threads)
        sb3_tuned = make_sb3(device)
        child = ChildSB3(device, threads, args.warmup)

        def timed(
            fn: Callable[[int], None], split_threads: bool, threads: int = threads
        ) -> Callable[[int], float]:
            def run(n: int) -> float:
                if split_threads:
                    learner_threads(threads)
                else:
                    torch.set_num_threads(threads)
                tune_malloc()
                return measure(fn, n)

            return run

        impls: dict[str, Callable[[int], float]] = {
            "ours": timed(impl_fns["ours"], split),
            "ours-1pool": timed(impl_fns["ours-1pool"], False),
            "sb3": child,
            "sb3+malloc": timed(sb3_tuned, False),
        }
        for extra in ("ours-droq", "ours-bf16", "ours-droq-bf16"):
            if extra in impl_fns:
                impls[extra] = timed(impl_fns[extra], split)
        for name in names:
            if name != "sb3":  # the child warmed up on start
                impls[name](args.warmup)
        rates: dict[str, list[float]] = {name: [] for name in names}
        for rep in range(args.reps):
            order = list(names) if rep % 2 == 0 else list(reversed(names))
            for name in order:
                rates[name].append(impls[name](args.updates))
        child.close()
        default_malloc()
        med = {k: statistics.median(v) for k, v in rates.items()}
        per_rep = {
            base: statistics.median(o / s for o, s in zip(rates["ours"], rates[base], strict=True))
            for base in ("sb3", "sb3+malloc", "ours-1pool")
        }
        if args.bf16:
            per_rep["bf16/sb3"] = statistics.median(
                o / s for o, s in zip(rates["ours-bf16"], rates["sb3"], strict=True)
            )
        rows.append((device, threads, med, per_rep, rates))
        print(f"{device}/{threads} threads done: medians {med}, per-rep ratios {per_rep}", flush=True)
    print(f"SAC update throughput: obs {OBS}, act {ACT}, batch {BATCH}, 2x256, torch {torch.__version__}")
    print("ours = the learner as train runs it (from 2 threads: the update's two halves side by side)")
    print("ours-1pool = the same update on one thread with torch's intra-op pool; sb3 = SB3 as shipped (own")
    print("process); sb3+malloc = SB3 with our glibc malloc thresholds")
    header = (
        f"{'device':<6} {'threads':>7} {'ours':>8} {'ours-1pool':>10} {'sb3':>8} {'sb3+malloc':>10} "
        f"{'ours/sb3':>9} {'ours/sb3+malloc':>15} {'ours/1pool':>10}"
    )
    if args.droq:
        print("ours-droq = ours with DroQ critics (dropout 0.01 + layer norm), threads used the same way")
        header += f" {'ours-droq':>9}"
    if args.bf16:
        print("ours-bf16 = ours with bf16 matmuls (autocast; master weights and optimiser fp32)")
        header += f" {'ours-bf16':>9} {'bf16/sb3':>8}" + (f" {'droq-bf16':>9}" if args.droq else "")
    print(header + "   (updates/s, medians; ratios = median of per-repetition ratios)")
    print("-" * len(header))
    for device, threads, med, per_rep, _ in rows:
        line = (
            f"{device:<6} {threads:>7} {med['ours']:>8.1f} {med['ours-1pool']:>10.1f} {med['sb3']:>8.1f} "
            f"{med['sb3+malloc']:>10.1f} {per_rep['sb3']:>9.2f} {per_rep['sb3+malloc']:>15.2f} "
            f"{per_rep['ours-1pool']:>10.2f}"
        )
        line += f" {med['ours-droq']:>9.1f}" if args.droq else ""
        if args.bf16:
            line += f" {med['ours-bf16']:>9.1f} {per_rep['bf16/sb3']:>8.2f}"
            line += f" {med['ours-droq-bf16']:>9.1f}" if args.droq else ""
        print(line)
    for device, threads, *_, rates in rows:
        raw = {k: [round(x) for x in v] for k, v in rates.items()}
        print(f"raw {device}/{threads}: {raw}")
    print_utd_table(rows)


#: A 500-step episode at the paper's 50 Hz, s: what the overlapped learner has to train on the previous one.
EPISODE_S = 500 / 50.0


def print_utd_table(rows: list[tuple[str, int, dict[str, float], dict[str, float], object]]) -> None:
    """What each measured update rate means for a robot at UTD 1, 5, 10, 20: updates per second needed to keep up
    (50 Hz x UTD), and the robot's wait per 500-step episode in the overlapped schedule, where the learner
    trains on one episode while the next is collected: max(0, 500 x UTD / rate - 10 s), reset time not counted
    (an operator's reset only shortens it)."""
    print(
        "\nUTD | needed updates/s | robot's wait per 500-step episode, s (overlapped), per learner and device"
    )
    for device, threads, med, *_ in rows:
        learners = [k for k in ("ours", "ours-bf16", "ours-droq", "ours-droq-bf16") if k in med]
        print(f"  {device}/{threads} threads: " + ", ".join(f"{k} {med[k]:.0f}/s" for k in learners))
        for utd in (1, 5, 10, 20):
            waits = ", ".join(f"{k} {max(0.0, 500 * utd / med[k] - EPISODE_S):.0f}" for k in learners)
            print(f"  {utd:>3} | {50 * utd:>16} | {waits}")


if __name__ == "__main__":
    main()
