"""Why do policies trip ``joint_limit``? Commanded against measured motor angles, from a run's episode logs.

For every episode of the runs given: how far each measured motor angle ran past its command (the tracking
error ``q - q_des`` at each policy step), split by how close the command was to the edge of the command range
(``|a| = 1`` puts a motor at nominal ± (swing + extension scale)); and for each episode that ended in
``joint_limit``: the tripping motor, its measured and commanded angle at the trip and over the steps before it,
its velocity and torque, the body's roll and pitch, and whether the policy was commanding the edge of the range.

    python scripts/joint_limit_trips.py runs/seed-0 runs/seed-1 --last 200   # the last 200 episodes of each

Prints a table per run, and with ``--json FILE`` writes every figure. Reads only the MCAP logs (``/motors``,
``/imu``, ``/safety``, ``/episode``): nothing is rerun.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from minitaur_hil.config import LegConfig, SafetyConfig
from minitaur_hil.logs.reader import read_episode

TOPICS = ("/motors", "/imu", "/safety")


def _arr(messages: list[dict[str, Any]], field: str) -> np.ndarray:
    return np.array([[math.nan if v is None else v for v in m[field]] for m in messages], dtype=float)


def episode_figures(path: Path, legs: LegConfig) -> dict[str, Any] | None:
    log = read_episode(path, TOPICS)
    motors, imu, safety = log.topic("/motors"), log.topic("/imu"), log.topic("/safety")
    if len(motors) < 2:
        return None
    q, q_des = _arr(motors, "q"), _arr(motors, "q_des")
    err = q - q_des
    top = legs.nominal_extension_rad + legs.extension_scale_rad + legs.swing_scale_rad
    bottom = legs.nominal_extension_rad - legs.extension_scale_rad - legs.swing_scale_rad
    trips = [m for m in safety if m.get("level") == "trip"]
    out: dict[str, Any] = {
        "file": path.name,
        "steps": len(motors) - 1,
        "end_reason": trips[-1]["reason"] if trips else "time_limit",
        # past the command in the direction of the nearest command edge: the overshoot that can trip
        "overshoot_high": err[q_des > top - 0.1],
        "overshoot_low": -err[q_des < bottom + 0.1],
        "abs_err": np.abs(err[np.isfinite(err)]),
        "max_q": float(np.nanmax(q)),
        "min_q": float(np.nanmin(q)),
        "max_q_des": float(np.nanmax(q_des)),
        "min_q_des": float(np.nanmin(q_des)),
    }
    if out["end_reason"] == "joint_limit":
        trip = trips[-1]
        k = len(motors) - 1
        # the watchdog names the motor ("motor 3 at 3.47 rad outside ..."); else the one farthest outside
        words = str(trip.get("message", "")).split()
        outside = np.abs(q[k] - np.clip(q[k], legs.joint_min_rad, legs.joint_max_rad))
        i = (
            int(words[1])
            if len(words) > 1 and words[0] == "motor" and words[1].isdigit()
            else int(np.nanargmax(outside))
        )
        window = slice(max(0, k - 5), k + 1)
        out["trip"] = {
            "motor": i,
            "step": k,
            "q": float(q[k, i]),
            "q_des": float(q_des[k, i]),
            "error": float(q[k, i] - q_des[k, i]),
            "q_des_before": [round(float(v), 3) for v in q_des[window, i]],
            "q_before": [round(float(v), 3) for v in q[window, i]],
            "qd": float(_arr(motors, "qd")[k, i]),
            "tau": float(_arr(motors, "tau")[k, i]),
            "roll": float(imu[-1]["roll"]) if imu else math.nan,
            "pitch": float(imu[-1]["pitch"]) if imu else math.nan,
            "command_at_edge": bool(q_des[k, i] > top - 0.05 or q_des[k, i] < bottom + 0.05),
            "message": trip.get("message", ""),
        }
    return out


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else math.nan


def run_figures(run: Path, last: int) -> dict[str, Any]:
    legs, safety = LegConfig(), SafetyConfig()
    files = (
        sorted((run / "episodes").glob("*.mcap"))[-last:]
        if last
        else sorted((run / "episodes").glob("*.mcap"))
    )
    episodes = [e for e in (episode_figures(f, legs) for f in files) if e is not None]
    high = np.concatenate([e["overshoot_high"] for e in episodes] or [np.zeros(0)])
    low = np.concatenate([e["overshoot_low"] for e in episodes] or [np.zeros(0)])
    abs_err = np.concatenate([e["abs_err"] for e in episodes] or [np.zeros(0)])
    trips = [e["trip"] | {"file": e["file"]} for e in episodes if "trip" in e]
    return {
        "run": str(run),
        "episodes": len(episodes),
        "end_reasons": {
            r: sum(e["end_reason"] == r for e in episodes)
            for r in sorted({e["end_reason"] for e in episodes})
        },
        "command_range_rad": [
            legs.nominal_extension_rad - legs.extension_scale_rad - legs.swing_scale_rad,
            legs.nominal_extension_rad + legs.extension_scale_rad + legs.swing_scale_rad,
        ],
        "trip_envelope_rad": [
            legs.joint_min_rad - safety.joint_margin_rad,
            legs.joint_max_rad + safety.joint_margin_rad,
        ],
        "abs_error_p50_p99_max": [
            pct(abs_err, 50),
            pct(abs_err, 99),
            float(abs_err.max()) if abs_err.size else math.nan,
        ],
        "overshoot_past_high_edge_p50_p99_max": [
            pct(high, 50),
            pct(high, 99),
            float(high.max()) if high.size else math.nan,
        ],
        "overshoot_past_low_edge_p50_p99_max": [
            pct(low, 50),
            pct(low, 99),
            float(low.max()) if low.size else math.nan,
        ],
        "steps_commanding_an_edge": int(high.size + low.size),
        "max_measured_q": max((e["max_q"] for e in episodes), default=math.nan),
        "min_measured_q": min((e["min_q"] for e in episodes), default=math.nan),
        "joint_limit_trips": trips,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--last", type=int, default=0, help="only the last N episodes of each run (0: all)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = [run_figures(run, args.last) for run in args.runs]
    for r in results:
        print(f"{r['run']}: {r['episodes']} episodes, end reasons {r['end_reasons']}")
        print(f"  command range {r['command_range_rad']} rad, trip envelope {r['trip_envelope_rad']} rad")
        print(f"  measured q in [{r['min_measured_q']:.3f}, {r['max_measured_q']:.3f}] rad")
        print("  |q - q_des| p50 / p99 / max: " + " / ".join(f"{v:.3f}" for v in r["abs_error_p50_p99_max"]))
        print(
            f"  overshoot past the command where it is within 0.1 rad of an edge ({r['steps_commanding_an_edge']} motor-steps):"
        )
        print(
            "    high edge p50 / p99 / max: "
            + " / ".join(f"{v:+.3f}" for v in r["overshoot_past_high_edge_p50_p99_max"])
        )
        print(
            "    low edge  p50 / p99 / max: "
            + " / ".join(f"{v:+.3f}" for v in r["overshoot_past_low_edge_p50_p99_max"])
        )
        for t in r["joint_limit_trips"]:
            print(
                f"  trip {t['file']} step {t['step']}: motor {t['motor']} q {t['q']:.3f} q_des {t['q_des']:.3f} "
                f"(error {t['error']:+.3f}), qd {t['qd']:+.1f} rad/s, tau {t['tau']:+.2f} N·m, roll {t['roll']:+.2f} "
                f"pitch {t['pitch']:+.2f}, command at the edge: {t['command_at_edge']}\n"
                f"      q_des before {t['q_des_before']}\n      q before     {t['q_before']}"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
