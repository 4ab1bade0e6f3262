"""Control-loop benchmark: software time per cycle and period jitter at 50 Hz real time, and the highest loop rate
sustained in lockstep.

Aims (issue 5): p99 software time ≤ 1 ms, jitter p99 ≤ 0.5 ms, lockstep rate above the 1 Mbit/s bus limit
(≈ 500 Hz for 8 MIT motors). Every loop step runs a 2×256 numpy policy (random weights) and the full pipeline:
bus cycle, IMU, supervisor, 112-d observation, policy, leg model, command checks, a StepRecord to a BoundedSink.

Real time, 50 Hz (RealTimeClock):
* ``rig`` — the light rig (``can.stand_rig.StandRig``) in real time (device models + joints on a stand, served
  from the DeviceHost thread);
* ``pybullet`` — the emulator in real-time mode (physics thread at 1 kHz in this process, like ``train``).
  Baseline in the same run: the bare clock (RealTimeClock ticking an empty loop), whose jitter is the floor.

Lockstep (SimClock, as fast as it goes):
* ``rig`` — the light rig (device models, no physics engine): the loop + drivers + device models;
* ``pybullet`` — the emulator with one 1 ms physics step per bus cycle.
  Baseline in the same run: bare ``MotorBus.cycle`` on the same rig (no loop around it).

"software" = bus round trip + the loop's own compute (everything but waiting for the tick); "compute" = the
loop's own work only. Median of ``--repeats`` runs. Run: ``.venv/bin/python scripts/bench_loop.py [--rt-priority 50]`` (the option puts
the control thread under SCHED_FIFO during the real-time runs, as on the robot; lockstep runs stay normal).
"""

from __future__ import annotations

import os

# The policy is a tiny mat-vec: BLAS worker threads only add wake-ups and spinning (set this on the robot too).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import contextlib
import itertools
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from minitaur_hil.can.stand_rig import RigSettings, StandRig
from minitaur_hil.config import RobotConfig, parse_robot_config
from minitaur_hil.control.clock import RealTimeClock, request_realtime_priority
from minitaur_hil.control.devices import MotorBusAdapter, rig_clock, rig_io
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.records import BoundedSink, StepRecord
from minitaur_hil.control.timing import TimingSummary
from minitaur_hil.rl.numpy_policy import NumpyPolicy


def make_policy(seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    sizes = [112, 256, 256]
    layers = [(rng.normal(0, 0.05, (o, i)), np.zeros(o)) for i, o in itertools.pairwise(sizes)]
    net = NumpyPolicy(
        layers,
        (rng.normal(0, 0.01, (8, 256)), np.zeros(8)),
        {
            "obs_spec": {"dim": 112},
            "action_spec": {"dim": 8},
            "config_hash": "bench",
            "hidden_sizes": [256, 256],
        },
    )
    return lambda x: net(x).astype(np.float64)


def config(policy_hz: float, clock: str = "lockstep", **extra: Any) -> RobotConfig:
    data: dict[str, Any] = {
        "rates": {"policy_hz": policy_hz},
        "mocap": {"required": False},
        "gains": {"stand_ramp_s": 0.1},
        "safestop": {"damping_s": 0.05},
        "emulator": {"clock": clock},
        # Benchmarks measure overruns, they must not end the run on them.
        "safety": {"overrun_streak": 10_000, "imu_timeout_s": 1.0, "can_timeout_cycles": 1000},
    }
    data.update(extra)
    return parse_robot_config(data)


RECORDER = "off"  # set per run: "off", "thread" or "process" (an MCAP EpisodeRecorder fed by the sink)


def run_loop(cfg: RobotConfig, io: Any, clock: Any, steps: int) -> tuple[TimingSummary, float, int]:
    """One episode of ``steps`` policy steps; returns timing of the policy phase, wall seconds and cycles.

    With ``RECORDER`` on, every StepRecord's messages go to an MCAP recorder, as in training.
    """
    records: list[StepRecord] = []
    recorder: Any = None
    tmp: Any = None
    consumer: Callable[[StepRecord], object] = records.append
    if RECORDER != "off":
        import tempfile

        from minitaur_hil.logs.recorder_api import open_recorder

        tmp = tempfile.TemporaryDirectory()
        recorder = open_recorder(tmp.name, {}, {}, writer=RECORDER)  # type: ignore[arg-type]
        recorder.start_episode(0)

        def consumer(record: StepRecord) -> None:
            t_ns = time.time_ns()
            for channel, message in record.to_messages().items():
                recorder.log(channel, t_ns, message)

    sink = BoundedSink(consumer)
    loop = ControlLoop(cfg, io, clock, sink=sink)
    policy = make_policy()
    start_cycles = [0]
    t_policy = [0.0]

    def timed(x: np.ndarray) -> np.ndarray:
        if not start_cycles[0]:
            start_cycles[0] = loop.timing.total_cycles
            t_policy[0] = time.perf_counter()
            loop.timing.reset()  # exclude the stand-up ramp from the figures
        return policy(x)

    result = loop.run_episode(timed, max_steps=steps)
    wall = time.perf_counter() - t_policy[0] - (result.safe_stop.duration_s if result.safe_stop else 0.0)
    sink.close()
    if recorder is not None:
        recorder.end_episode({})
        recorder.close()
        if recorder.drops:
            raise RuntimeError(f"the recorder dropped {recorder.drops} messages")
        tmp.cleanup()
    if result.reason.value != "time_limit":
        raise RuntimeError(f"benchmark episode ended early: {result.reason.value} {result.event}")
    return result.timing, wall, loop.timing.total_cycles - start_cycles[0]


RT_PRIORITY = 0  # set from --rt-priority


@contextlib.contextmanager
def control_priority() -> Iterator[bool]:
    """SCHED_FIFO for the control thread only while a real-time run lasts (threads started before keep theirs)."""
    granted = RT_PRIORITY > 0 and request_realtime_priority(RT_PRIORITY)
    try:
        yield granted
    finally:
        if granted:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def bare_clock_jitter(period_s: float, cycles: int) -> float:
    clock = RealTimeClock()
    jitters = []
    with control_priority():
        clock.start(period_s)
        for _ in range(cycles):
            scheduled, actual = clock.wait_next()
            jitters.append(actual - scheduled)
    return float(np.percentile(jitters, 99))


def realtime_rig(steps: int) -> tuple[TimingSummary, float]:
    cfg = config(50.0)
    rig = StandRig(RigSettings(pose=2.0)).start()
    io = rig_io(rig, reply_timeout_s=0.01)
    try:
        with control_priority():
            timing, _, _ = run_loop(cfg, io, rig_clock(rig), steps)
    finally:
        io.close()
        rig.close()
    return timing, 0.0


def realtime_pybullet(steps: int) -> tuple[TimingSummary, float]:
    from minitaur_hil.control.opened_robot import open_robot

    cfg = config(50.0, clock="realtime")
    with open_robot(cfg) as robot, control_priority():
        robot.reset_robot()
        timing, _, _ = run_loop(cfg, robot.io, robot.clock, steps)
    return timing, 0.0


def lockstep_rig(steps: int) -> tuple[float, float, TimingSummary]:
    """(loop rate Hz, bare MotorBus.cycle rate Hz, timing) on the device-model stand rig."""
    from minitaur_hil.can.motor_bus import MotorCommand

    cfg = config(500.0)
    rig = StandRig(RigSettings(step_s=1.0 / cfg.rates.bus_hz, threaded=False, pose=2.0))
    io = rig_io(rig)
    try:
        timing, wall, cycles = run_loop(cfg, io, rig_clock(rig), steps)
        assert isinstance(io.motors, MotorBusAdapter)
        commands = [MotorCommand.limp()] * 8
        t0 = time.perf_counter()
        for _ in range(steps):
            io.motors.bus.cycle(commands)
        bare = steps / (time.perf_counter() - t0)
    finally:
        io.close()
        rig.close()
    return cycles / wall, bare, timing


def lockstep_pybullet(steps: int) -> tuple[float, float, TimingSummary]:
    from minitaur_hil.can.motor_bus import MotorCommand
    from minitaur_hil.control.opened_robot import open_robot

    cfg = config(1000.0)  # control period 1 ms = one physics step per bus cycle
    with open_robot(cfg) as robot:
        robot.reset_robot()
        timing, wall, cycles = run_loop(cfg, robot.io, robot.clock, steps)
        commands = [MotorCommand.limp()] * 8
        t0 = time.perf_counter()
        for _ in range(steps):
            robot.motor_bus.cycle(commands)
        bare = steps / (time.perf_counter() - t0)
    return cycles / wall, bare, timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--realtime-steps", type=int, default=500, help="policy steps per real-time run (50 Hz)"
    )
    parser.add_argument("--lockstep-steps", type=int, default=3000, help="steps per lockstep run")
    parser.add_argument("--skip-pybullet", action="store_true")
    parser.add_argument(
        "--recorder",
        choices=("off", "thread", "process", "all"),
        default="all",
        help="real-time runs with the MCAP recorder on (thread or process writer); 'all' = off, thread, process",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority of the control thread in real-time runs",
    )
    args = parser.parse_args()
    global RT_PRIORITY
    RT_PRIORITY = args.rt_priority
    console = Console(width=160)

    modes = ("off", "thread", "process") if args.recorder == "all" else (args.recorder,)
    robots: list[tuple[str, Callable[[int], tuple[TimingSummary, float]]]] = [("rig", realtime_rig)]
    lockstep: list[tuple[str, Callable[[int], tuple[float, float, TimingSummary]]]] = [("rig", lockstep_rig)]
    if not args.skip_pybullet:
        robots.append(("pybullet", realtime_pybullet))
        lockstep.append(("pybullet", lockstep_pybullet))
    realtime = [(name, bench, mode) for name, bench in robots for mode in modes]

    floor = statistics.median(bare_clock_jitter(0.02, args.realtime_steps) for _ in range(args.repeats))
    priority = f", SCHED_FIFO {RT_PRIORITY}" if RT_PRIORITY else ", normal priority"
    table = Table(title=f"50 Hz real time (median of {args.repeats}; ms{priority})")
    for column in (
        "robot",
        "MCAP recorder",
        "software p50",
        "software p99",
        "compute p50",
        "compute p99",
        "bus p99",
        "jitter p99",
        "bare clock jitter p99",
        "overruns",
    ):
        table.add_column(column, justify="right")
    global RECORDER
    for name, rt_bench, mode in realtime:
        RECORDER = mode
        runs = [rt_bench(args.realtime_steps)[0] for _ in range(args.repeats)]
        RECORDER = "off"

        def med(field: str, runs: list[TimingSummary] = runs) -> float:
            return float(statistics.median(getattr(r, field) for r in runs)) * 1e3

        table.add_row(
            name,
            mode,
            f"{med('software_p50'):.3f}",
            f"{med('software_p99'):.3f}",
            f"{med('compute_p50'):.3f}",
            f"{med('compute_p99'):.3f}",
            f"{med('bus_p99'):.3f}",
            f"{med('jitter_p99'):.3f}",
            f"{floor * 1e3:.3f}",
            str(int(statistics.median(r.overruns for r in runs))),
        )
    console.print(table)

    rates = Table(title=f"lockstep, highest sustained rate (median of {args.repeats}; Hz)")
    for column in (
        "robot",
        "loop rate",
        "bare MotorBus.cycle rate",
        "loop / bare",
        "aim",
        "compute p50 ms",
        "compute p99 ms",
    ):
        rates.add_column(column, justify="right")
    for name, bench in lockstep:
        results = [bench(args.lockstep_steps) for _ in range(args.repeats)]
        loop_rate = statistics.median(r[0] for r in results)
        bare = statistics.median(r[1] for r in results)
        c50 = statistics.median(r[2].compute_p50 for r in results) * 1e3
        c99 = statistics.median(r[2].compute_p99 for r in results) * 1e3
        rates.add_row(
            name,
            f"{loop_rate:.0f}",
            f"{bare:.0f}",
            f"{loop_rate / bare:.2f}",
            "> 500",
            f"{c50:.3f}",
            f"{c99:.3f}",
        )
    console.print(rates)


if __name__ == "__main__":
    main()
