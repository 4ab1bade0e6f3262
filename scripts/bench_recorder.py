"""Benchmark the episode recorder: the cost of a log() call on the caller's thread, the writer's sustained
throughput, and how late a 200 Hz control thread wakes up while the writer works.

    .venv/bin/python scripts/bench_recorder.py [--repeats 5] [--seconds 3]

Each figure is the median over repeats; ratios are against a baseline measured in the same run:
- log() cost vs. a bare Python method call that appends the same tuple to a list (the floor for any API);
- wake-up lateness with the recorder on vs. the same loop with logging off.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from minitaur_hil.logs import channels
from minitaur_hil.logs.process_recorder import ProcessEpisodeRecorder
from minitaur_hil.logs.recorder import EpisodeRecorder

WRITERS: dict[str, Callable[..., Any]] = {"thread": EpisodeRecorder, "process": ProcessEpisodeRecorder}

BUS_HZ = 200  # bus cycle: 8 commands + 8 replies per cycle
POLICY_HZ = 50
CAN_PER_CYCLE = 16


def _motors(k: int) -> dict[str, Any]:
    return {
        "step": k,
        "q": np.full(8, 0.1 * k),
        "qd": np.zeros(8),
        "tau": np.zeros(8),
        "temperature": np.full(8, 30.0),
        "fault": np.zeros(8, dtype=np.int64),
        "fresh": [True] * 8,
        "q_des": np.zeros(8),
        "kp": np.full(8, 3.0),
        "kd": np.full(8, 0.1),
    }


class _Floor:
    """The baseline: a method call with log()'s signature that appends the same tuple to a list."""

    def __init__(self) -> None:
        self.items: list[tuple[Any, ...]] = []

    def log(self, channel: str, t_ns: int, message: dict[str, Any]) -> bool:
        self.items.append(("m", channel, t_ns, message))
        return True


def _percentiles_us(samples: list[int]) -> tuple[float, float]:
    arr = np.asarray(samples, dtype=np.float64) / 1e3
    return float(np.median(arr)), float(np.percentile(arr, 99))


def _time_calls(call: Callable[[int], object], n: int) -> list[int]:
    clock = time.perf_counter_ns
    out = []
    for k in range(n):
        t0 = clock()
        call(k)
        out.append(clock() - t0)
    return out


def bench_call_cost(tmp: Path, n: int) -> dict[str, tuple[float, float]]:
    message = _motors(1)
    floor = _Floor()
    results = {"floor": _percentiles_us(_time_calls(lambda k: floor.log("/motors", k, message), n))}
    messages = [_motors(k) for k in range(n)]  # built beforehand: only the call is timed
    with EpisodeRecorder(tmp / "cost", fsync=True, max_queue=10 * n) as rec:
        rec.start_episode(0)
        results["log"] = _percentiles_us(_time_calls(lambda k: rec.log("/motors", k, messages[k]), n))
        payload = bytes(8)
        results["log_can"] = _percentiles_us(_time_calls(lambda k: rec.log_can(k, 0x08, payload), n))
        rec.end_episode({})
    return results


def bench_throughput(tmp: Path, cycles: int, factory: Callable[..., Any]) -> tuple[float, float, float]:
    """Queue ``cycles`` bus cycles' worth of messages at once, then time the writer draining them."""
    rec = factory(tmp / "throughput", fsync=True, max_queue=cycles * (CAN_PER_CYCLE + 4))
    rec.start_episode(0)
    rec.flush()
    t0 = time.perf_counter()
    count = 0
    t_ns = time.time_ns()
    for k in range(cycles):
        t_ns += 5_000_000
        rec.log(channels.MOTORS, t_ns, _motors(k))
        rec.log(channels.IMU, t_ns, {"roll": 0.01, "pitch": 0.02, "roll_rate": 0.1, "pitch_rate": 0.2})
        rec.log(channels.TIMING, t_ns, {"step": k, "period_s": 0.005, "jitter_s": 1e-5, "can_rtt_s": 0.001})
        count += 3
        for i in range(CAN_PER_CYCLE):
            rec.log_can(t_ns, 0x08 + (i % 8), bytes([k & 0xFF, i, 1, 2, 3, 4, 5, 6]), is_rx=i >= 8)
            count += 1
        if k % (BUS_HZ // POLICY_HZ) == 0:
            rec.log(
                channels.OBSERVATION, t_ns, {"step": k, "obs": np.zeros(12), "policy_input": np.zeros(112)}
            )
            rec.log(channels.ACTION, t_ns, {"step": k, "action": np.zeros(8)})
            count += 2
    assert rec.flush(600)
    done = time.perf_counter()
    rec.end_episode({})
    rec.close()
    size = sum(p.stat().st_size for p in (tmp / "throughput").glob("*.mcap"))
    assert rec.drops == 0, rec.drops_by_channel
    seconds = done - t0
    return count / seconds, size / seconds / 1e6, size / count


def bench_wakeups(
    tmp: Path, seconds: float, factory: Callable[..., Any] | None, backlog: int = 0
) -> tuple[float, float, float]:
    """A 200 Hz loop that sleeps to each deadline and logs one bus cycle's records; lateness in µs.

    ``backlog`` messages queued before the loop keep the writer thread busy (encoding, compressing) for the
    whole run: the worst case for GIL contention with the control thread.
    """
    period = 1.0 / BUS_HZ
    rec = None
    if factory is not None:
        rec = factory(tmp / f"wake-{backlog}-{time.time_ns()}", fsync=True, max_queue=backlog + 100_000)
        rec.start_episode(0)
        for k in range(backlog):
            rec.log(channels.MOTORS, k, _motors(k))
    late: list[float] = []
    deadline = time.perf_counter() + period
    k = 0
    end = time.perf_counter() + seconds
    while deadline < end:
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        late.append((time.perf_counter() - deadline) * 1e6)
        t_ns = time.time_ns()
        if rec is not None:
            rec.log(channels.MOTORS, t_ns, _motors(k))
            rec.log(channels.TIMING, t_ns, {"step": k, "period_s": period})
            for i in range(CAN_PER_CYCLE):
                rec.log_can(t_ns, 0x08 + (i % 8), bytes(8), is_rx=i >= 8)
            if k % 4 == 0:
                rec.log(
                    channels.OBSERVATION,
                    t_ns,
                    {"step": k, "obs": np.zeros(12), "policy_input": np.zeros(112)},
                )
        deadline += period
        k += 1
    if rec is not None:
        rec.end_episode({})
        rec.close()
    arr = np.asarray(late)
    return float(np.median(arr)), float(np.percentile(arr, 99)), float(arr.max())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=20_000, help="log() calls timed per repeat")
    parser.add_argument("--cycles", type=int, default=4_000, help="bus cycles queued per throughput repeat")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each wake-up run, s")
    args = parser.parse_args()
    console = Console()
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        costs = [bench_call_cost(tmp / f"c{r}", args.calls) for r in range(args.repeats)]
        rates = {
            label: [bench_throughput(tmp / f"t{label}{r}", args.cycles, factory) for r in range(args.repeats)]
            for label, factory in WRITERS.items()
        }
        backlog = int(args.seconds * 40_000)  # more than the writer drains in the run
        wakes: dict[str, list[tuple[float, float, float]]] = {"off": []}
        for _ in range(args.repeats):  # interleaved, so that a noisy neighbour hits every variant alike
            wakes["off"].append(bench_wakeups(tmp, args.seconds, None))
            for label, factory in WRITERS.items():
                wakes.setdefault(f"{label}", []).append(bench_wakeups(tmp, args.seconds, factory))
                wakes.setdefault(f"{label}, saturated", []).append(
                    bench_wakeups(tmp, args.seconds, factory, backlog)
                )

    def med(values: list[float]) -> float:
        return statistics.median(values)

    table = Table(
        title=f"log() cost on the caller's thread (µs, median of {args.repeats} × {args.calls} calls)"
    )
    for column in ("call", "median µs", "p99 µs", "median / floor"):
        table.add_column(column, justify="right")
    floor = med([c["floor"][0] for c in costs])
    for key in ("floor", "log", "log_can"):
        median = med([c[key][0] for c in costs])
        table.add_row(
            key, f"{median:.2f}", f"{med([c[key][1] for c in costs]):.2f}", f"{median / floor:.1f}×"
        )
    console.print(table)

    need = BUS_HZ * (3 + CAN_PER_CYCLE) + POLICY_HZ * 2
    table = Table(
        title=f"writer throughput (median of {args.repeats}, fsync on, zstd, {args.cycles} cycles queued)"
    )
    for column in (
        "writer",
        "messages/s",
        "MB/s on disk",
        "bytes/message",
        f"needed at {BUS_HZ} Hz bus",
        "headroom",
    ):
        table.add_column(column, justify="right")
    for label, runs in rates.items():
        msgs = med([r[0] for r in runs])
        table.add_row(
            label,
            f"{msgs:,.0f}",
            f"{med([r[1] for r in runs]):.2f}",
            f"{med([r[2] for r in runs]):.0f}",
            f"{need:,}",
            f"{msgs / need:.1f}×",
        )
    console.print(table)

    table = Table(
        title=f"{BUS_HZ} Hz loop wake-up lateness (µs, median of {args.repeats} × {args.seconds:g} s)"
    )
    for column in ("writer", "median", "p99", "max", "median / off", "p99 / off"):
        table.add_column(column, justify="right")
    wake_off = wakes["off"]
    for label, runs in wakes.items():
        # Ratios per repeat against the "off" run right before it, then the median of those ratios.
        median_ratio = med([w[0] / off[0] for w, off in zip(runs, wake_off, strict=True)])
        p99_ratio = med([w[1] / off[1] for w, off in zip(runs, wake_off, strict=True)])
        table.add_row(
            label,
            f"{med([w[0] for w in runs]):.0f}",
            f"{med([w[1] for w in runs]):.0f}",
            f"{med([w[2] for w in runs]):.0f}",
            f"{median_ratio:.2f}×",
            f"{p99_ratio:.2f}×",
        )
    console.print(table)


if __name__ == "__main__":
    main()
