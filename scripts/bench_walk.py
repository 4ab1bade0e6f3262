"""Benchmark: does the emulated Minitaur learn to walk? Trains several seeds with the paper's SAC settings and
evaluates every kept policy snapshot with `minitaur-hil evaluate` (5 episodes each, from start poses of their
own: the mean, its 95 % interval, the fall and trip rates).

    python scripts/bench_walk.py --seeds 0 1 2 --steps 160000 --runs runs/walk      # train (or resume), evaluate
    python scripts/bench_walk.py --seeds 0 1 2 --steps 160000 --runs runs/walk --no-train   # evaluate only
    python scripts/bench_walk.py --seeds 0 1 2 --steps 20000 --runs runs/droq --config droq.toml  # [sac] overrides
    python scripts/bench_walk.py --steps 80000 --runs runs/walk-overlap --schedule overlap --baseline runs/walk

Each seed is a `minitaur-hil train` process (run dir RUNS/seed-N, log RUNS/seed-N.log; an existing run is
resumed, so a sweep cut short goes on where it stopped). The training settings are RUNS/train.toml: one torch
thread per run, plus the [sac] table of --config. Then each run's snapshots (policy/steps_*.npz, one per 10k
steps) are evaluated: RUNS/seed-N/evaluation.json. The table gives the upright forward speed from `evaluate`
at the milestones (the first snapshot at or past each), mean and per seed; the steps and episodes at which the
evaluated policy first reached the target speed (snapshot resolution, 10k steps); falls per 100 training
episodes; and the run's wall time (collection + updates, from metrics.csv).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

MILESTONES = (10_000, 20_000, 40_000, 80_000, 160_000)


def cli() -> list[str]:
    exe = shutil.which("minitaur-hil")
    return [exe] if exe else [sys.executable, "-m", "minitaur_hil"]


def write_train_config(runs: Path, extra: Path | None, torch_threads: int) -> Path:
    """RUNS/train.toml: the sweep's training settings, shared by its seeds (kept once written)."""
    path = runs / "train.toml"
    lines = [f"torch_threads = {torch_threads}"]
    if extra is not None:
        data = tomllib.loads(extra.read_text(encoding="utf-8"))
        unknown = set(data) - {"sac"}
        if unknown:
            raise SystemExit(f"{extra}: only a [sac] table is taken here, not {sorted(unknown)}")
        if data.get("sac"):
            lines.append("[sac]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in data["sac"].items()]
    text = "\n".join(lines) + "\n"
    if path.exists() and path.read_text(encoding="utf-8") != text:
        raise SystemExit(
            f"{path} holds other settings than asked for: use another --runs, or the same --config"
        )
    path.write_text(text, encoding="utf-8")
    return path


def train(runs: Path, seed: int, steps: int, config: Path, schedule: str) -> int:
    run = runs / f"seed-{seed}"
    args = [*cli(), "train", "--run-dir", str(run), "--config", str(config), "--seed", str(seed)]
    args += ["--steps", str(steps), "--auto-reset"] + (["--sync"] if schedule == "sync" else [])
    if (run / "config.toml").exists():
        args.append("--resume")
    with (runs / f"seed-{seed}.log").open("a", encoding="utf-8") as log:
        log.write(f"\n$ {' '.join(args)}\n")
        log.flush()
        return subprocess.run(args, stdout=log, stderr=subprocess.STDOUT, check=False).returncode


def evaluate(runs: Path, seed: int, episodes: int) -> list[dict[str, Any]]:
    run = runs / f"seed-{seed}"
    args = [*cli(), "evaluate", "--run-dir", str(run), "--checkpoints", "--episodes", str(episodes), "--json"]
    (run / "evaluation.json").unlink(
        missing_ok=True
    )  # a failed evaluation must not leave an old table standing
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        print(f"seed {seed}: evaluate exited {done.returncode}\n{done.stderr[-2000:]}", file=sys.stderr)
        return []
    reports: list[dict[str, Any]] = json.loads(done.stdout)
    (run / "evaluation.json").write_text(json.dumps(reports, indent=1), encoding="utf-8")
    return reports


def metrics(runs: Path, seed: int) -> list[dict[str, str]]:
    path = runs / f"seed-{seed}" / "metrics.csv"
    if not path.is_file():
        return []  # a run that never finished an episode
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def snapshot_speeds(reports: list[dict[str, Any]]) -> list[tuple[int, float]]:
    """(training steps, evaluated upright speed) of each snapshot, in step order (the latest included)."""
    points = {int(r["env_steps"]): float(r["mean"]["upright_speed_m_s"]) for r in reports if r["env_steps"]}
    return sorted(points.items())


def snapshot_intervals(reports: list[dict[str, Any]]) -> dict[int, tuple[float, float, float]]:
    """Per snapshot's training steps: the 95 % half-width of its speed (NaN for one episode or an evaluation
    from before the interval was reported), its fall rate and its trip rate."""
    out = {}
    for r in reports:
        if r["env_steps"]:
            half = (r.get("ci95", {}).get("upright_speed_m_s") or [math.nan, math.nan])[1]
            out[int(r["env_steps"])] = (
                math.nan if half is None else float(half), float(r.get("fall_rate") or 0.0),
                float(r.get("trip_rate") or 0.0),
            )  # fmt: skip
    return out


def at_milestone(points: list[tuple[int, float]], milestone: int) -> float:
    """The speed of the first snapshot at or past ``milestone`` (NaN when the run has not got there)."""
    for steps, speed in points:
        if steps >= milestone:
            return speed
    return math.nan


def fmt(value: float, spec: str = ".3f") -> str:
    return "-" if math.isnan(value) else format(value, spec)


def summarise(runs: Path, seeds: list[int], target: float, milestones: tuple[int, ...]) -> str:
    """The result table (markdown), from the runs' evaluation.json and metrics.csv files."""
    per_seed: dict[int, dict[str, Any]] = {}
    for seed in seeds:
        path = runs / f"seed-{seed}" / "evaluation.json"
        reports = json.loads(path.read_text(encoding="utf-8")) if path.exists() else []
        rows = metrics(runs, seed)
        points = snapshot_speeds(reports)
        first = next((steps for steps, speed in points if speed >= target), None)
        first_half = next((steps for steps, speed in points if speed >= 0.5), None)
        episodes_at = {int(r["total_steps"]): n for n, r in enumerate(rows, start=1)}  # one row per episode
        falls = sum(int(r["terminated"]) for r in rows)
        per_seed[seed] = {
            "points": points,
            "intervals": snapshot_intervals(reports),
            "first_steps": first,
            "first_episodes": episodes_at.get(first) if first is not None else None,
            "first_half": first_half,
            "best": max(points, key=lambda p: p[1]) if points else None,
            "episodes": len(rows),
            "steps": int(rows[-1]["total_steps"]) if rows else 0,
            "falls_per_100": 100.0 * falls / max(len(rows), 1),
            "wall_min": sum(float(r["wall_s"]) + float(r["update_s"]) for r in rows) / 60.0,
        }
    lines = [
        "| steps | mean upright speed (m/s) | " + " | ".join(f"seed {s}" for s in seeds) + " |",
        "|---|---|" + "---|" * len(seeds),
    ]
    for m in milestones:
        speeds = [at_milestone(per_seed[s]["points"], m) for s in seeds]
        known = [v for v in speeds if not math.isnan(v)]
        mean = sum(known) / len(known) if len(known) == len(seeds) else math.nan
        cells = []
        for s, v in zip(seeds, speeds, strict=True):
            step = next((steps for steps, _ in per_seed[s]["points"] if steps >= m), None)
            half, fall, trip = per_seed[s]["intervals"].get(step, (math.nan, 0.0, 0.0))
            cells.append(fmt(v) + ("" if math.isnan(half) else f" ± {half:.3f}")
                         + (f" (falls {fall:.0%}, trips {trip:.0%})" if fall or trip else ""))  # fmt: skip
        lines.append(f"| {m // 1000}k | {fmt(mean)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        (
            f"| seed | steps collected | episodes | first ≥ {target} m/s (steps / episodes) | first ≥ 0.5 m/s "
            "(steps) | best snapshot (m/s at steps) | falls per 100 episodes | wall time (min) |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in seeds:
        d = per_seed[s]
        first_text = (
            "not yet" if d["first_steps"] is None else f"{d['first_steps']:,} / {d['first_episodes']}"
        )
        half_text = "not yet" if d["first_half"] is None else f"{d['first_half']:,}"
        best = "-" if d["best"] is None else f"{d['best'][1]:.3f} at {d['best'][0]:,}"
        lines.append(
            f"| {s} | {d['steps']:,} | {d['episodes']} | {first_text} | {half_text} | {best} | {d['falls_per_100']:.1f} | "
            f"{d['wall_min']:.0f} |"
        )
    return "\n".join(lines)


def milestone_speeds(runs: Path, seeds: list[int], milestone: int) -> list[float]:
    """Each seed's evaluated upright speed at ``milestone`` (NaN where a seed has no snapshot there)."""
    speeds = []
    for seed in seeds:
        path = runs / f"seed-{seed}" / "evaluation.json"
        reports = json.loads(path.read_text(encoding="utf-8")) if path.exists() else []
        speeds.append(at_milestone(snapshot_speeds(reports), milestone))
    return speeds


def compare(runs: Path, baseline: Path, seeds: list[int], milestones: tuple[int, ...]) -> str:
    """This sweep against a baseline sweep (same seeds) at each milestone: means, seed spreads, difference.

    The seed spread is the sample standard deviation over seeds; "difference / spread" divides the difference
    of the means by the pooled spread of the two sweeps, so values within about +-1 are seed noise.
    """
    lines = [
        (
            f"| steps | {runs.name} mean (sd) | {baseline.name} mean (sd) | difference | difference / pooled sd |"
            " per seed (this, baseline) |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for m in milestones:
        this, base = milestone_speeds(runs, seeds, m), milestone_speeds(baseline, seeds, m)
        if any(math.isnan(v) for v in this + base):
            lines.append(f"| {m // 1000}k | - | - | - | - | not reached by every seed |")
            continue
        sd_this, sd_base = statistics.stdev(this), statistics.stdev(base)
        pooled = math.sqrt((sd_this**2 + sd_base**2) / 2)
        diff = statistics.mean(this) - statistics.mean(base)
        pairs = ", ".join(f"{a:.3f}/{b:.3f}" for a, b in zip(this, base, strict=True))
        ratio = diff / pooled if pooled > 0 else math.nan
        lines.append(
            f"| {m // 1000}k | {statistics.mean(this):.3f} ({sd_this:.3f}) | {statistics.mean(base):.3f} "
            f"({sd_base:.3f}) | {diff:+.3f} | {fmt(ratio, '+.2f')} | {pairs} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=160_000, help="control steps per seed")
    parser.add_argument("--runs", type=Path, default=Path("runs") / "walk", help="folder of the seeds' runs")
    parser.add_argument("--config", type=Path, default=None, help="TOML with a [sac] table of overrides")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per training run")
    parser.add_argument("--jobs", type=int, default=None, help="runs at once (default: every seed)")
    parser.add_argument("--eval-episodes", type=int, default=5,
                        help="episodes per snapshot, each from a start pose of its own (evaluate's default), "
                             "so a snapshot's speed comes with its 95 %% interval")  # fmt: skip
    parser.add_argument("--target", type=float, default=0.32, help="speed to reach, m/s (the paper's 0.32)")
    parser.add_argument("--schedule", choices=("sync", "overlap"), default="sync",
                        help="train's schedule: the paper's alternating one (default) or overlapped")  # fmt: skip
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another sweep's folder (same seeds): also print this sweep against it")  # fmt: skip
    parser.add_argument("--no-train", action="store_true", help="evaluate and tabulate the runs as they are")
    parser.add_argument("--no-eval", action="store_true", help="tabulate the existing evaluation.json files")
    args = parser.parse_args()

    args.runs.mkdir(parents=True, exist_ok=True)
    jobs = args.jobs or len(args.seeds)
    started = time.monotonic()
    if not args.no_train:
        config = write_train_config(args.runs, args.config, args.torch_threads)
        with ThreadPoolExecutor(jobs) as pool:
            codes = list(
                pool.map(lambda s: train(args.runs, s, args.steps, config, args.schedule), args.seeds)
            )
        for seed, code in zip(args.seeds, codes, strict=True):
            print(f"seed {seed}: train exited {code} (log {args.runs / f'seed-{seed}.log'})")
    if not args.no_eval:
        with ThreadPoolExecutor(jobs) as pool:
            list(pool.map(lambda s: evaluate(args.runs, s, args.eval_episodes), args.seeds))
    milestones = tuple(m for m in MILESTONES if m <= args.steps) or (args.steps,)
    print(summarise(args.runs, args.seeds, args.target, milestones))
    if args.baseline is not None:
        print(f"\n{args.runs} against {args.baseline}:\n")
        print(compare(args.runs, args.baseline, args.seeds, milestones))
    print(f"\nbench_walk wall time {time.monotonic() - started:.0f} s")


if __name__ == "__main__":
    main()
