"""Benchmark: a training run in the built-in emulator with the paper's settings.

Reports forward speed against steps and episodes, wall time, and the split of wall time between physics,
the CAN bus cycle, the safety supervisor, the policy forward pass and the learner. The split comes from
timing wrappers installed by this script around those functions (never in the product code path).

    python scripts/bench_train.py --steps 50000 --run-dir runs/bench-50k
    python scripts/bench_train.py --steps 3000 --quick        # a smoke run of the script itself
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

TOTALS: defaultdict[str, float] = defaultdict(float)
CALLS: defaultdict[str, int] = defaultdict(int)


def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TOTALS[name] += time.perf_counter() - t0
            CALLS[name] += 1

    return wrapper


def instrument() -> None:
    from minitaur_hil.can.motor_bus import MotorBus
    from minitaur_hil.emulator.emulator import Emulator
    from minitaur_hil.safety.supervisor import Supervisor
    from minitaur_hil.system.learner import Learner
    from minitaur_hil.system.policies import GaussianNumpyPolicy, UniformRandomPolicy

    Emulator._advance = timed("physics (inside the bus cycle)", Emulator._advance)  # type: ignore[method-assign]
    MotorBus.cycle = timed("bus cycle (incl. waiting on physics)", MotorBus.cycle)  # type: ignore[method-assign]
    Supervisor.check = timed("safety supervisor", Supervisor.check)  # type: ignore[method-assign]
    GaussianNumpyPolicy.__call__ = timed("policy forward", GaussianNumpyPolicy.__call__)  # type: ignore[method-assign]
    UniformRandomPolicy.__call__ = timed("policy forward", UniformRandomPolicy.__call__)  # type: ignore[method-assign]
    Learner.update = timed("learner updates", Learner.update)  # type: ignore[method-assign]
    Learner.accept = timed("learner ingest (durable replay)", Learner.accept)  # type: ignore[method-assign]
    Learner.checkpoint = timed("checkpoint", Learner.checkpoint)  # type: ignore[method-assign]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reward-scale", type=float, default=1.0)
    parser.add_argument("--torch-threads", type=int, default=None)
    parser.add_argument("--bin", type=int, default=5_000, help="steps per row of the speed table")
    parser.add_argument("--quick", action="store_true", help="small networks and early learning (smoke test)")
    args = parser.parse_args()

    from minitaur_hil.config import load_robot_config
    from minitaur_hil.system.config import TrainConfig
    from minitaur_hil.system.metrics import read_csv
    from minitaur_hil.system.trainer import train_in_process

    instrument()
    run_dir = args.run_dir or Path("runs") / f"bench-train-{time.strftime('%Y%m%d-%H%M%S')}"
    sac: dict[str, Any] = {"learning_starts": 500, "hidden_sizes": [64, 64]} if args.quick else {}
    train = TrainConfig(
        seed=args.seed, total_steps=args.steps, reward_scale=args.reward_scale, torch_threads=args.torch_threads,
        sac=sac,
    )  # fmt: skip
    t0 = time.perf_counter()
    summary = train_in_process(load_robot_config(None), train, run_dir, console=None)
    wall = time.perf_counter() - t0

    rows = read_csv(run_dir / "metrics.csv")
    print(
        f"\n{summary.text()}\nwall {wall:.0f} s = {wall / max(summary.env_steps, 1) * 1e3:.2f} ms per control step"
    )
    print(f"\n{'steps':>8} {'episodes':>9} {'mean speed m/s':>15} {'best speed m/s':>15} {'mean return':>12}")
    bins: dict[int, list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        bins[(int(r["total_steps"]) - 1) // args.bin].append(r)
    for b in sorted(bins):
        rs = bins[b]
        speeds = [float(r["speed_m_s"]) for r in rs]
        returns = [float(r["return"]) for r in rs]
        print(
            f"{(b + 1) * args.bin:>8} {int(rs[-1]['episode']):>9} {sum(speeds) / len(speeds):>15.3f} "
            f"{max(speeds):>15.3f} {sum(returns) / len(returns):>12.3f}"
        )
    print(f"\n{'part':<40} {'seconds':>9} {'share of wall':>14} {'calls':>9}")
    for name, total in sorted(TOTALS.items(), key=lambda kv: -kv[1]):
        print(f"{name:<40} {total:>9.1f} {total / wall:>13.1%} {CALLS[name]:>9}")
    print(
        "\nin lockstep physics runs inside the bus cycle (the bus pumps the emulator after sending), so the bus\n"
        "cycle's own share is (bus cycle - physics)."
    )


if __name__ == "__main__":
    main()
