"""Benchmark the CAN drivers: codec µs per frame, and ``MotorBus.cycle()`` round trips for 8 motors + IMU.

    .venv/bin/python scripts/bench_can.py [--cycles 3000] [--repeats 5]

Transports: python-can's virtual bus and the project's inproc bus (device models in their own thread, and
in the caller's thread as a lockstep emulator runs them), and socketcand across processes (``minitaur-hil
bus serve`` in a child process). Each is compared with a baseline measured in the same run: bare python-can
sends of the same 8 commands and receives of the 8 replies, against a trivial echo responder (which also
sends the 4 IMU frames per cycle) or against the same served devices. Medians of repeated runs;
timings are wall clock on a shared machine, so read the ratios more than the absolute values.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable

import can
from rich.console import Console
from rich.table import Table

from minitaur_hil.can.config import MitRanges, default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.mit import MitCodec
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig

COMMANDS = [MotorCommand.hold(0.1 * i, 5.0, 0.2) for i in range(8)]


def per_call_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs)


def codec_rows(repeats: int) -> list[tuple[str, float]]:
    from minitaur_hil.can.dbc import load_shipped

    codec = MitCodec(MitRanges())
    cmd = codec.pack_command(0.3, 0.1, 5.0, 0.2, 0.5)
    reply = codec.pack_reply(8, 0.3, 0.1, 0.5, 30, 0)
    db = load_shipped("mit_motor.dbc")
    cmd_msg, rep_msg = db.get_message_by_name("MIT_CMD_FL_L"), db.get_message_by_name("MIT_REPLY")
    values = {"p_des": 0.3, "v_des": 0.1, "kp": 5.0, "kd": 0.2, "t_ff": 0.5}

    def host_decode() -> object:
        r = codec.unpack_reply(reply)
        return codec.position(r.p_raw), codec.velocity(r.v_raw), codec.torque(r.t_raw)

    n = 20000
    return [
        (
            "host: pack_command (clamp, float32 truncation)",
            per_call_us(lambda: codec.pack_command(0.3, 0.1, 5.0, 0.2, 0.5), n, repeats),
        ),
        ("host: reply decode (unpack + SI)", per_call_us(host_decode, n, repeats)),
        ("device: unpack_command (float32)", per_call_us(lambda: codec.unpack_command(cmd), n, repeats)),
        (
            "device: pack_reply (float32, wrap)",
            per_call_us(lambda: codec.pack_reply(8, 0.3, 0.1, 0.5, 30, 0), n, repeats),
        ),
        ("baseline: cantools encode (strict)", per_call_us(lambda: cmd_msg.encode(values), n, repeats)),
        ("baseline: cantools decode", per_call_us(lambda: rep_msg.decode(reply), n, repeats)),
    ]


def stats_us(samples: list[float]) -> tuple[float, float]:
    s = sorted(samples)
    return statistics.median(s) * 1e6, s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6


def time_cycles(motors: MotorBus, cycles: int) -> tuple[list[float], int]:
    for _ in range(200):
        motors.cycle(COMMANDS)
    out = []
    missing0 = motors.stats.missing
    for _ in range(cycles):
        t = time.perf_counter()
        motors.cycle(COMMANDS)
        out.append(time.perf_counter() - t)
    return out, motors.stats.missing - missing0


def echo_baseline(client: can.BusABC, cycles: int, serve: Callable[[], None] | None) -> list[float]:
    """8 limp commands out, 8 replies (ID 0) back, python-can only: no codec, no MotorBus bookkeeping."""
    data = MitCodec(MitRanges()).pack_command(0.0, 0.0, 0.0, 0.0, 0.0)
    msgs = [can.Message(arbitration_id=8 + i, data=data, is_extended_id=False) for i in range(8)]
    out = []
    for k in range(cycles + 200):
        t = time.perf_counter()
        for m in msgs:
            client.send(m)
        if serve is not None:
            serve()
        got = 0
        while got < 8:
            msg = client.recv(timeout=0.5)
            if msg is None:
                break
            got += msg.arbitration_id == 0
        if k >= 200:
            out.append(time.perf_counter() - t)
    return out


class EchoResponder:
    """Answers every 8-byte frame with a reply on ID 0, and every 8th with 4 IMU-sized frames."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.n = 0
        self.stop = threading.Event()

    def poll(self, timeout: float = 0.0) -> None:
        while (msg := self.bus.recv(timeout=timeout)) is not None:
            timeout = 0.0
            self.bus.send(can.Message(arbitration_id=0, data=msg.data, is_extended_id=False))
            self.n += 1
            if self.n % 8 == 0:
                for ident in (5, 0x22, 0x32, 0x11):
                    self.bus.send(can.Message(arbitration_id=ident, data=bytes(6), is_extended_id=False))

    def run(self) -> None:
        while not self.stop.is_set():
            self.poll(0.05)


def bench_in_process(
    cycles: int, transport: str, threaded: bool
) -> tuple[tuple[float, float], tuple[float, float], int, float]:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    dev_time: list[float] = []
    settings = RigSettings(step_s=0.002, threaded=threaded, transport=transport, channel=channel)  # type: ignore[arg-type]
    with StandRig(settings) as robot:
        bus = open_bus(robot.spec)

        def pump() -> None:
            t = time.perf_counter()
            robot.host.poll(0.0)
            dev_time.append(time.perf_counter() - t)

        motors = MotorBus(
            bus, robot.motor_configs, reply_timeout_s=0.05, imu=Imu(), after_send=None if threaded else pump
        )
        motors.enable()
        samples, missing = time_cycles(motors, cycles)
        assert motors.imu is not None and motors.imu.latest().fresh, "IMU sample not fresh after the run"
        motors.close()
        bus.shutdown()
    # host-side software time (lockstep only): the cycle minus the devices' and physics' share
    host_only = (
        (statistics.median(samples) - statistics.median(dev_time[-cycles:])) * 1e6 if dev_time else 0.0
    )
    base_bus = open_bus(f"{transport}:{channel}-echo")
    far = open_bus(f"{transport}:{channel}-echo")
    echo = EchoResponder(far)
    if threaded:
        th = threading.Thread(target=echo.run, daemon=True)
        th.start()
        base = echo_baseline(base_bus, cycles, None)
        echo.stop.set()
        th.join()
    else:
        base = echo_baseline(base_bus, cycles, lambda: echo.poll(0.0))
    base_bus.shutdown()
    far.shutdown()
    return stats_us(samples), stats_us(base), missing, host_only


def bench_socketcand(cycles: int) -> tuple[tuple[float, float], tuple[float, float], int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", "bus", "serve", "--port", "0", "--duration-s", "600"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        spec = proc.stdout.readline().strip().rsplit(" as ", 1)[-1]
        bus = open_bus(spec)
        motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.05, imu=Imu())
        motors.enable()
        samples, missing = time_cycles(motors, cycles)
        motors.disable()
        base = echo_baseline(bus, cycles, None)  # same server and devices, bare python-can client
        motors.close()
        bus.shutdown()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return stats_us(samples), stats_us(base), missing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    sys.setswitchinterval(2e-4)  # the reader and the device thread hand the GIL back and forth per frame
    console = Console(width=150)  # readable when piped to a log file

    t = Table(title="MIT codec, µs per frame (median of repeats)")
    t.add_column("operation")
    t.add_column("µs", justify="right")
    for name, us in codec_rows(args.repeats):
        t.add_row(name, f"{us:.2f}")
    console.print(t)

    t = Table(title=f"cycle(): 8 motors + IMU, {args.cycles} cycles, µs")
    for col in (
        "transport",
        "median",
        "p99",
        "baseline median",
        "baseline p99",
        "ratio",
        "missing",
        "host software",
    ):
        t.add_column(col, justify="right" if col != "transport" else "left")
    for label, transport, threaded in (
        ("virtual, device thread", "virtual", True),
        ("virtual, lockstep (one thread)", "virtual", False),
        ("inproc, device thread", "inproc", True),
        ("inproc, lockstep (one thread)", "inproc", False),
    ):
        (m, p), (bm, bp), miss, host = bench_in_process(args.cycles, transport, threaded)
        t.add_row(
            label,
            f"{m:.0f}",
            f"{p:.0f}",
            f"{bm:.0f}",
            f"{bp:.0f}",
            f"{m / bm:.2f}",
            str(miss),
            f"{host:.0f}" if not threaded else "-",
        )
    (m, p), (bm, bp), miss = bench_socketcand(args.cycles)
    t.add_row(
        "socketcand, cross-process",
        f"{m:.0f}",
        f"{p:.0f}",
        f"{bm:.0f}",
        f"{bp:.0f}",
        f"{m / bm:.2f}",
        str(miss),
        "-",
    )
    t.caption = (
        "baseline: bare python-can, 8 commands out and 8 replies back, against an echo responder "
        "(in process) or the same served device models (socketcand); host software = lockstep cycle "
        "minus the device models' and physics' time"
    )
    console.print(t)


if __name__ == "__main__":
    main()
