"""Trips and falls of training runs: per run, the end reasons of its training episodes after ``--after`` steps
(per 100 episodes), and, where ``RUN.eval.json`` exists beside the run (written by
``minitaur-hil evaluate --run-dir RUN --episodes 10 --randomize --json > RUN.eval.json``), its evaluation: upright
speed with the 95 % interval and the end reasons (issue 22.1).

    python scripts/trip_summary.py runs/j2-s0 runs/j2-s1 runs/j2-s2 --after 40000
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import Counter
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--after", type=int, default=40_000, help="count training episodes past this step")
    args = parser.parse_args()
    print(f"| run | training episodes after {args.after // 1000}k | joint_limit per 100 | falls (tilt, height) "
          "per 100 | evaluation: upright speed ± 95 % | evaluation ends |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for run in args.runs:
        with (run / "metrics.csv").open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if float(r["total_steps"]) > args.after]
        ends = Counter(r["end_reason"] for r in rows)
        n = max(len(rows), 1)
        falls = ends["fall_tilt"] + ends["fall_height"] + ends["roll_limit"]
        evaluation, reasons = "-", "-"
        report_path = run.with_name(run.name + ".eval.json")
        if report_path.exists():
            (report,) = json.loads(report_path.read_text())
            mean, half = report["ci95"]["upright_speed_m_s"]
            evaluation = f"{mean:.3f} ± {half:.3f} m/s at {report['env_steps']} steps"
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(report["end_reasons"].items()))
        print(f"| {run.name} | {len(rows)} | {100 * ends['joint_limit'] / n:.1f} ({ends['joint_limit']}) | "
              f"{100 * falls / n:.1f} | {evaluation} | {reasons} |")  # fmt: skip


if __name__ == "__main__":
    main()
