"""Benchmark: a training run in the built-in emulator with the paper's settings.

Reports forward speed against steps and episodes, wall time, and the split of wall time between physics,
the CAN bus cycle, the safety supervisor, the policy forward pass and the learner. The split comes from
timing wrappers installed by this script around those functions (never in the product code path).

    python scripts/bench_train.py --steps 10000 --run-dir runs/bench-10k   # overlapped, then --sync
    python scripts/bench_train.py --steps 3000 --quick        # a smoke run of the script itself

Per schedule: wall time per 10k steps and projected for 160k, collection steps/s, updates/s (over the
learner's update time), and how long each side waited on the other.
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


def run_mode(mode: str, args: argparse.Namespace, root: Path, precision: str = "fp32") -> dict[str, Any]:
    """One training in ``mode`` ("overlap" or "sync") with the learner's ``precision``; its figures."""
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.system.config import TrainConfig
    from minitaur_hil.system.metrics import read_csv
    from minitaur_hil.system.trainer import train_in_process

    sac: dict[str, Any] = {"learning_starts": 500, "hidden_sizes": [64, 64]} if args.quick else {}
    train = TrainConfig(
        seed=args.seed, total_steps=args.steps, reward_scale=args.reward_scale, torch_threads=args.torch_threads,
        sac=sac, precision=precision,
    )  # fmt: skip
    TOTALS.clear()
    CALLS.clear()
    t0 = time.perf_counter()
    run_dir = root / (mode if precision == "fp32" else f"{mode}-{precision}")
    summary = train_in_process(load_robot_config(None), train, run_dir, console=None, schedule=mode)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    rows = read_csv(run_dir / "metrics.csv")
    collect_s = sum(float(r["collect_s"] or 0.0) for r in rows)
    update_s = sum(float(r["update_s"] or 0.0) for r in rows)
    steps = max(summary.env_steps, 1)
    return {
        "mode": mode if precision == "fp32" else f"{mode}/{precision}", "summary": summary, "rows": rows, "wall": wall, "steps": summary.env_steps,
        "updates": summary.updates, "collect_s": collect_s, "update_s": update_s,
        "per_10k_s": wall / steps * 10_000, "projected_160k_min": wall / steps * 160_000 / 60,
        "collect_steps_s": summary.env_steps / max(collect_s, 1e-9),
        "updates_s": summary.updates / max(update_s, 1e-9),
        "collector_waited_s": summary.split.get("collection waited for the learner", 0.0),
        "learner_waited_s": max(0.0, wall - update_s),
        "split": dict(TOTALS), "calls": dict(CALLS),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument(
        "--modes", default="overlap,sync", help="schedules to run, in this order (same settings)"
    )
    parser.add_argument(
        "--precisions", default="fp32", help="learner precisions to run each schedule with, e.g. fp32,bf16"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reward-scale", type=float, default=1.0)
    parser.add_argument("--torch-threads", type=int, default=None)
    parser.add_argument("--bin", type=int, default=5_000, help="steps per row of the speed table")
    parser.add_argument("--quick", action="store_true", help="small networks and early learning (smoke test)")
    args = parser.parse_args()

    instrument()
    root = args.run_dir or Path("runs") / f"bench-train-{time.strftime('%Y%m%d-%H%M%S')}"
    results = [
        run_mode(mode.strip(), args, root, precision.strip())
        for mode in args.modes.split(",")
        if mode.strip()
        for precision in args.precisions.split(",")
        if precision.strip()
    ]

    print(
        f"\n{args.steps} steps per mode, paper's SAC settings{' (quick)' if args.quick else ''}; runs in {root}"
    )
    header = (
        f"{'mode':<13} {'wall s':>8} {'s/10k':>7} {'160k min':>9} {'collect steps/s':>16} {'updates/s':>10} "
        f"{'collector waited s':>19} {'learner waited s':>17}"
    )
    print(header)
    for r in results:
        print(
            f"{r['mode']:<13} {r['wall']:>8.0f} {r['per_10k_s']:>7.0f} {r['projected_160k_min']:>9.1f} "
            f"{r['collect_steps_s']:>16.1f} {r['updates_s']:>10.1f} {r['collector_waited_s']:>19.0f} "
            f"{r['learner_waited_s']:>17.0f}"
        )
    if len(results) == 2 and results[1]["wall"] > 0:
        print(
            f"\n{results[1]['mode']} / {results[0]['mode']} wall time: {results[1]['wall'] / results[0]['wall']:.2f}x"
        )
    for r in results:
        print(f"\n[{r['mode']}] {r['summary'].text()}")
        print(
            f"{'steps':>8} {'episodes':>9} {'mean speed m/s':>15} {'best speed m/s':>15} {'mean return':>12}"
        )
        bins: dict[int, list[dict[str, str]]] = defaultdict(list)
        count: dict[int, int] = {}  # episodes so far at the end of each bin (rows are one per episode)
        for n, row in enumerate(r["rows"], start=1):
            bins[(int(row["total_steps"]) - 1) // args.bin].append(row)
            count[(int(row["total_steps"]) - 1) // args.bin] = n
        for b in sorted(bins):
            rs = bins[b]
            speeds = [float(x["speed_m_s"]) for x in rs]
            returns = [float(x["return"]) for x in rs]
            print(
                f"{(b + 1) * args.bin:>8} {count[b]:>9} {sum(speeds) / len(speeds):>15.3f} "
                f"{max(speeds):>15.3f} {sum(returns) / len(returns):>12.3f}"
            )
        print(f"{'part (this process)':<40} {'seconds':>9} {'share of wall':>14} {'calls':>9}")
        for name, total in sorted(r["split"].items(), key=lambda kv: -kv[1]):
            print(f"{name:<40} {total:>9.1f} {total / r['wall']:>13.1%} {r['calls'][name]:>9}")
    print(
        "\nIn lockstep physics runs inside the bus cycle (the bus pumps the emulator after sending), so the bus\n"
        "cycle's own share is (bus cycle - physics). In overlap mode the learner's updates run in its own process\n"
        "and do not appear in the split; 'learner waited' is wall time minus its update time."
    )


if __name__ == "__main__":
    main()
