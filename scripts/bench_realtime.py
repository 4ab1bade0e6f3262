"""Benchmark: the real-time path against a separately running emulator, as a lab rehearses the bench.

Starts ``minitaur-hil emulate`` (real time, socketcand and NatNet on loopback) with ``--write-robot``, then over
that robot file (mode hardware, its defaults unchanged):

1. ``stand`` for ``--stand-s`` seconds, in this process (the library's loop, no live view);
2. ``train --robot FILE --reset-command 'emulate reset'`` for ``--train-steps`` steps as a subprocess (the
   collector and its learner process on the same machine as the emulator), read back from its episode logs.

For each it prints the control loop's software time (bus round trip + compute) p50/p99, the period's jitter
p99, overruns per 1000 cycles, the CAN round trip (send to the last reply) p50/p99, and the age of the mocap
pose the loop used (p50/p99); for train also the episodes' end reasons. ``--compare-lockstep RUN`` adds, per
milestone, the learning figures of this real-time run next to a lockstep run of the same seed.

    python scripts/bench_realtime.py --stand-s 10 --train-steps 2000
    python scripts/bench_realtime.py --train-steps 20000 --paper --run-dir runs/realtime20k \\
        --compare-lockstep runs/lockstep20k      # 20k real time vs `train --steps 20000 --seed 0`
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

TRAIN_SMALL = """
torch_threads = 1
[sac]
hidden_sizes = [64, 64]
batch_size = 64
learning_starts = 500
"""


def start_emulator(robot_file: Path) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    cmd = [sys.executable, "-m", "minitaur_hil", "emulate", "--can", "socketcand:127.0.0.1:0", "--natnet-port",
           "0", "--control-port", "0", "--write-robot", str(robot_file), "--json"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("{"):
            return proc, json.loads(line)
    raise SystemExit("the emulator printed no addresses")


def pct(values: list[float] | np.ndarray, q: float, scale: float = 1e3) -> float:
    return (
        float(np.percentile(np.asarray(values, dtype=np.float64), q)) * scale if len(values) else float("nan")
    )


def stand_figures(robot_file: Path, control: str, seconds: float) -> dict[str, Any]:
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.opened_robot import open_robot
    from minitaur_hil.emulator.control_channel import ControlClient

    host, port = control.rsplit(":", 1)
    with ControlClient(host, int(port)) as client:
        client.reset()
    config = load_robot_config(robot_file)
    ages: list[float] = []
    with open_robot(config) as robot:
        loop = ControlLoop(config, robot.io, robot.clock)
        done = threading.Event()

        def sample() -> None:  # the age of the pose the loop used, at each policy tick it published
            last_step = None
            while not done.wait(0.005):
                status = loop.status
                if status is not None and status.pose is not None and status.step != last_step:
                    last_step = status.step
                    ages.append(status.t - status.pose.t_receive)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            result = loop.stand(duration_s=seconds)
        finally:
            done.set()
            sampler.join()
    t = result.timing
    return {
        "end": result.reason.value,
        "cycles": t.cycles,
        "software p50 ms": t.software_p50 * 1e3,
        "software p99 ms": t.software_p99 * 1e3,
        "jitter p99 ms": t.jitter_p99 * 1e3,
        "overruns / 1000 cycles": 1000.0 * t.overruns / max(t.cycles, 1),
        "CAN round trip p50 ms": t.bus_p50 * 1e3,
        "CAN round trip p99 ms": t.bus_p99 * 1e3,
        "mocap age p50 ms": pct(ages, 50),
        "mocap age p99 ms": pct(ages, 99),
    }


def train_figures(
    robot_file: Path, control: str, run_dir: Path, steps: int, paper: bool, seed: int
) -> dict[str, Any]:
    from minitaur_hil.emulator.control_channel import ControlClient
    from minitaur_hil.logs.reader import log_files, read_episode
    from minitaur_hil.system.metrics import read_csv

    host, port = control.rsplit(":", 1)
    with ControlClient(host, int(port)) as client:
        client.reset()  # the operator puts the robot back before the first episode
    cmd = [sys.executable, "-m", "minitaur_hil", "train", "--robot", str(robot_file), "--run-dir", str(run_dir),
           "--steps", str(steps), "--seed", str(seed), "--reset-command",
           f"{sys.executable} -m minitaur_hil emulate reset --control {control}"]  # fmt: skip
    if not paper:
        config = run_dir.parent / f"{run_dir.name}-train.toml"
        config.write_text(TRAIN_SMALL)
        cmd += ["--config", str(config)]
    if (run_dir / "config.toml").exists():
        cmd.append("--resume")
    t0 = time.monotonic()
    done = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, check=False)
    wall = time.monotonic() - t0
    if done.returncode != 0:
        print(done.stdout[-3000:], done.stderr[-3000:], sep="\n")
        raise SystemExit(f"train exited {done.returncode}")
    software, jitter, rtt, ages, overruns, n = [], [], [], [], 0, 0
    for path in log_files(run_dir / "episodes"):
        log = read_episode(path, topics=("/timing", "/mocap"))
        for m in log.messages.get("/timing", []):
            d = m.data
            software.append(d["can_rtt_s"] + d["compute_s"])
            jitter.append(abs(d["jitter_s"]))
            rtt.append(d["can_rtt_s"])
            overruns += bool(d["overrun"])
            n += 1
        for m in log.messages.get("/mocap", []):
            if m.data.get("age_s") is not None:  # the loop's own figure (t_receive is on its monotonic clock)
                ages.append(m.data["age_s"])
    rows = read_csv(run_dir / "metrics.csv")
    return {
        "episodes": len(rows),
        "wall s": wall,
        "end reasons": dict(Counter(r["end_reason"] for r in rows)),
        "policy steps logged": n,
        "software p50 ms": pct(software, 50),
        "software p99 ms": pct(software, 99),
        "jitter p99 ms": pct(jitter, 99),
        "overruns / 1000 policy steps": 1000.0 * overruns / max(n, 1),
        "CAN round trip p50 ms": pct(rtt, 50),
        "CAN round trip p99 ms": pct(rtt, 99),
        "mocap age p50 ms": pct(ages, 50),
        "mocap age p99 ms": pct(ages, 99),
    }


def learning(run_dir: Path, milestones: list[int]) -> dict[int, dict[str, float]]:
    """Per milestone: mean return and speed of the training episodes in the 2k steps before it, alpha, Q."""
    from minitaur_hil.system.metrics import read_csv

    rows = read_csv(run_dir / "metrics.csv")
    out: dict[int, dict[str, float]] = {}
    for m in milestones:
        window = [r for r in rows if m - 2000 < int(r["total_steps"]) <= m]
        if not window:
            continue
        last = window[-1]
        out[m] = {
            "return": float(np.mean([float(r["return"]) for r in window])),
            "speed m/s": float(np.mean([float(r["speed_m_s"]) for r in window])),
            "alpha": float(last["alpha"]),
            "entropy": float(last["entropy"]),
            "q1": float(last["q1"]),
        }
    return out


def show(title: str, figures: dict[str, Any]) -> None:
    print(f"\n{title}")
    for key, value in figures.items():
        print(f"  {key:<30} {value:.2f}" if isinstance(value, float) else f"  {key:<30} {value}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--stand-s", type=float, default=10.0, help="seconds of stand (0: skip)")
    parser.add_argument("--train-steps", type=int, default=2000, help="control steps of train (0: skip)")
    parser.add_argument(
        "--paper", action="store_true", help="the paper's SAC settings (default: a small net)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/bench-realtime"))
    parser.add_argument("--compare-lockstep", type=Path, default=None, help="a lockstep run of the same seed")
    args = parser.parse_args()
    args.run_dir.parent.mkdir(parents=True, exist_ok=True)
    robot_file = args.run_dir.parent / f"{args.run_dir.name}-robot.toml"
    emulator, info = start_emulator(robot_file)
    try:
        print(f"emulator: {info}; robot file {robot_file}: {tomllib.loads(robot_file.read_text())['bus']}")
        print(f"load average before: {os.getloadavg()}")
        if args.stand_s > 0:
            show(
                f"stand, {args.stand_s:g} s (bus 200 Hz)",
                stand_figures(robot_file, info["control"], args.stand_s),
            )
        if args.train_steps > 0:
            figures = train_figures(
                robot_file, info["control"], args.run_dir, args.train_steps, args.paper, args.seed
            )
            show(
                f"train, {args.train_steps} steps (collector + learner process + emulator on this machine)",
                figures,
            )
    finally:
        emulator.terminate()
        emulator.wait(30)
    if args.compare_lockstep is not None:
        milestones = [m for m in (2000, 5000, 10000, 15000, 20000) if m <= args.train_steps]
        real, lock = learning(args.run_dir, milestones), learning(args.compare_lockstep, milestones)
        print(
            "\nsteps | real time: return, speed, alpha, entropy, Q | lockstep: return, speed, alpha, entropy, Q"
        )
        for m in milestones:
            if m in real and m in lock:
                r, s = real[m], lock[m]
                print(f"{m:>6} | " + ", ".join(f"{v:.3g}" for v in r.values()) + " | "
                      + ", ".join(f"{v:.3g}" for v in s.values()))  # fmt: skip


if __name__ == "__main__":
    main()
