"""Emulator speed: lockstep control steps per second through the full CAN + NatNet path vs bare physics.

Every variant runs the same open-loop trot (50 Hz control, 1 kHz physics, 20 sim steps per control step);
variants are interleaved in each round so that machine noise hits them alike, and the table shows the median
over rounds. Variants:

* ``bare physics``    — ``MinitaurWorld.step(20)`` with the commands written straight into the world.
* ``CAN+NatNet, 1 thread`` — ``MotorBus(after_send=emulator.poll)`` + ``Imu``, a NatNet client connected and
  receiving: the in-process path for training (no thread hand-offs), on the drivers' ``inproc`` bus (no
  per-frame deep copy) and on python-can's ``virtual`` bus.
* ``CAN+NatNet, host thread`` — the DeviceHost serving from its own thread (python-can ``virtual``).
* ``socketcand`` (``--socketcand``) — the cross-process transport (client and server in this process).

Real-time factor = control steps per second x 0.02 s. Run: ``.venv/bin/python scripts/bench_emulator.py``
(``--steps 200 --rounds 5`` by default).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import uuid
from collections.abc import Callable

import numpy as np
from rich.console import Console
from rich.table import Table

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.emulator import Emulator, EmulatorConfig
from minitaur_hil.emulator.world import MinitaurWorld, WorldConfig
from minitaur_hil.mocap.urls import open_source

KP, KD = 8.6, 0.13
PERIOD = 0.02
PHASE = np.array([0.0, math.pi, math.pi, 0.0])


def trot(k: int) -> np.ndarray:
    """Motor angles (joint frame) of an open-loop trot at 2 Hz, step k of 50 Hz."""
    theta = 2 * math.pi * 2.0 * k * PERIOD + PHASE
    swing, ext = 0.3 * np.sin(theta), 2.0 + 0.3 * np.cos(theta)
    m = np.empty(8)
    for i in range(4):
        s = 1.0 if i < 2 else -1.0
        m[2 * i], m[2 * i + 1] = ext[i] - s * swing[i], ext[i] + s * swing[i]
    return m


class Bare:
    name = "bare physics"

    def __init__(self) -> None:
        self.world = MinitaurWorld(WorldConfig())
        self.world.reset()
        self.k = 0

    def run(self, steps: int) -> tuple[float, float]:
        w, ones, zeros = self.world, np.ones(8), np.zeros(8)
        t, c = time.perf_counter(), time.process_time()
        for _ in range(steps):
            w.command(trot(self.k), zeros, np.full(8, KP), np.full(8, KD), zeros, ones)
            w.step(20)
            self.k += 1
        return steps / (time.perf_counter() - t), steps / (time.process_time() - c)

    def close(self) -> None:
        self.world.close()


class FullPath:
    """Emulator + MotorBus + Imu + a NatNet client: everything the control loop touches."""

    def __init__(self, name: str, can: str, threaded: bool) -> None:
        self.name = name
        self.emu = Emulator(EmulatorConfig(can=can, serve_in_thread=threaded)).start()
        self.bus = open_bus(self.emu.can_spec)
        self.imu = Imu()
        self.motors = MotorBus(
            self.bus,
            default_motor_configs(),
            reply_timeout_s=1.0,
            imu=self.imu,
            after_send=None if threaded else self.emu.poll,
        )
        self.motors.enable(timeout_s=1.0)
        url = self.emu.natnet_url
        assert url is not None
        self.mocap = open_source(url)
        self.mocap.start()
        self.k = 0
        self.samples = 0

    def run(self, steps: int) -> tuple[float, float]:
        t, c = time.perf_counter(), time.process_time()
        for _ in range(steps):
            q = trot(self.k)
            self.motors.cycle([MotorCommand.hold(float(q[i]), KP, KD) for i in range(8)])
            self.imu.latest()
            self.samples += len(self.mocap.drain())
            self.k += 1
        return steps / (time.perf_counter() - t), steps / (time.process_time() - c)

    def close(self) -> None:
        self.mocap.close()
        self.motors.close()
        self.bus.shutdown()
        self.emu.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=200, help="control steps per round (default 200)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds; the median is reported (default 5)")
    parser.add_argument("--socketcand", action="store_true", help="also measure the socketcand transport")
    args = parser.parse_args()

    makers: list[Callable[[], Bare | FullPath]] = [
        Bare,
        lambda: FullPath("CAN+NatNet, 1 thread, inproc", f"inproc:{uuid.uuid4().hex}", threaded=False),
        lambda: FullPath("CAN+NatNet, 1 thread, virtual", f"virtual:{uuid.uuid4().hex}", threaded=False),
        lambda: FullPath("CAN+NatNet, host thread, virtual", f"virtual:{uuid.uuid4().hex}", threaded=True),
    ]
    if args.socketcand:
        makers.append(lambda: FullPath("socketcand (TCP loopback)", "socketcand:127.0.0.1:0", threaded=True))
    variants = [make() for make in makers]
    wall: dict[str, list[float]] = {v.name: [] for v in variants}
    cpu: dict[str, list[float]] = {v.name: [] for v in variants}
    try:
        for v in variants:
            v.run(20)  # warm-up
        for _ in range(args.rounds):
            for v in variants:
                w, c = v.run(args.steps)
                wall[v.name].append(w)
                cpu[v.name].append(c)
    finally:
        for v in variants:
            v.close()

    bare_wall, bare_cpu = statistics.median(wall[Bare.name]), statistics.median(cpu[Bare.name])
    table = Table(
        title=f"emulator lockstep speed ({args.rounds} rounds x {args.steps} control steps, median)"
    )
    for column in (
        "path",
        "steps/s wall",
        "min..max",
        "vs bare",
        "real-time factor",
        "steps/s CPU",
        "vs bare (CPU)",
    ):
        table.add_column(column, justify="right" if column != "path" else "left")
    for name, values in wall.items():
        w, c = statistics.median(values), statistics.median(cpu[name])
        table.add_row(
            name,
            f"{w:.1f}",
            f"{min(values):.0f}..{max(values):.0f}",
            f"{w / bare_wall:.0%}",
            f"{w * PERIOD:.2f}x",
            f"{c:.1f}",
            f"{c / bare_cpu:.0%}",
        )
    Console(width=140).print(table)
    Console().print(
        "wall = elapsed time (what a run takes on this machine now); CPU = this process's CPU time, all its "
        "threads (robust against other load on a shared machine). Real-time factor = wall steps/s x 0.02 s."
    )
    mocap = [v for v in variants if isinstance(v, FullPath)]
    Console().print(f"NatNet samples received by the clients: {[v.samples for v in mocap]}")


if __name__ == "__main__":
    main()
