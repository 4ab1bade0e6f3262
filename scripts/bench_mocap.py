"""Mocap reader benchmarks: microseconds per parsed NatNet frame, and loopback latency from
``NatNetServer.send_frame`` to the sample being available from ``MocapSource`` (median, p99).

Each figure is the median of repeated runs, with a baseline measured in the same run:
- parsing: header split + one rigid-body ``struct.unpack_from`` (the floor of any parser);
- latency: a bare UDP datagram over loopback to a thread blocked in ``recvfrom``.

Usage: ``.venv/bin/python scripts/bench_mocap.py [--frames 2000] [--repeats 7]``
"""

from __future__ import annotations

import argparse
import math
import socket
import statistics
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.table import Table

from minitaur_hil.mocap.drops import DropReason
from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_frame import (
    FrameLayout,
    FrameOfData,
    LabeledMarker,
    RigidBodyData,
    decode_frame,
    encode_frame,
)
from minitaur_hil.mocap.natnet_messages import ServerInfo, split_packet
from minitaur_hil.mocap.natnet_protocol import NatNetProtocol
from minitaur_hil.mocap.natnet_server import NatNetServer, RigidBodyPose

FIXTURE = Path(__file__).resolve().parent.parent / "tests/fixtures/natnet/mocapframe_packet_v3.bin"
_RB = struct.Struct("<i3f4ffh")


def _synthetic(n_bodies: int, n_markers: int, layout: FrameLayout) -> bytes:
    bodies = tuple(
        RigidBodyData(i, 0.1 * i, 1.0, -0.5, 0.0, 0.0, 0.0, 1.0, 0.0005, 1) for i in range(n_bodies)
    )
    markers = tuple(LabeledMarker(i, 0.1, 1.0, -0.5, 0.02, 10, 0.0002) for i in range(n_markers))
    frame = FrameOfData(1, bodies, 1.0, 10, 20, 30, labeled_markers=markers, precision_timestamp=(0, 0))
    return encode_frame(frame, layout)


def _per_call_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(runs)


def bench_parse(n: int, repeats: int) -> list[tuple[str, float, float, float]]:
    cases: list[tuple[str, bytes, FrameLayout]] = []
    if FIXTURE.is_file():
        cases.append(("Motive 2.1 capture (3.0, 1 RB, 11 markers)", FIXTURE.read_bytes(), FrameLayout.V3))
    cases += [
        ("synthetic 4.1, 1 RB", _synthetic(1, 0, FrameLayout.V41), FrameLayout.V41),
        ("synthetic 4.1, 10 RB + 50 markers", _synthetic(10, 50, FrameLayout.V41), FrameLayout.V41),
    ]
    rows = []
    for label, datagram, layout in cases:
        rows.append(
            (
                label,
                _per_call_us(_floor_call(datagram), n, repeats),
                _per_call_us(_decode_call(datagram, layout), n, repeats),
                _per_call_us(_reader_call(datagram, layout), n, repeats),
            )
        )
    return rows


def _floor_call(datagram: bytes) -> Callable[[], object]:
    def call() -> object:
        _, payload = split_packet(datagram)
        return _RB.unpack_from(payload, 16)

    return call


def _decode_call(datagram: bytes, layout: FrameLayout) -> Callable[[], object]:
    def call() -> object:
        return decode_frame(split_packet(datagram)[1], layout)

    return call


def _reader_call(datagram: bytes, layout: FrameLayout) -> Callable[[], object]:
    """The client's whole per-datagram path: header, gate, ordering, Z-up conversion, MocapSample objects."""
    session = NatNetProtocol(lambda reason: None, lambda name, n: None)
    version = (4, 1, 0, 0) if layout is FrameLayout.V41 else (3, 0, 0, 0)
    info = ServerInfo("Motive", (3, 1, 0, 0), version, 10_000_000, 1511, False, "239.255.42.99")
    session.handle(info.encode(), 0.0)
    # One pre-built datagram per frame number, so the ordering check passes and no copy is timed.
    frames = []
    for number in range(1, 4097):
        buf = bytearray(datagram)
        struct.pack_into("<i", buf, 4, number)
        frames.append(bytes(buf))
    state = {"i": 0}

    def call() -> object:
        # Wrapping from 4096 back to 1 reads as a server restart (> 1000 frames back): accepted, counted.
        i = state["i"] % len(frames)
        state["i"] = i + 1
        return session.handle(frames[i], 1.0)

    return call


def _percentile(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(p / 100 * len(ordered)) - 1)]


def bench_udp_baseline(frames: int) -> list[float]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    arrived = threading.Event()
    stamps: list[float] = []

    def receive() -> None:
        for _ in range(frames):
            rx.recvfrom(65536)
            stamps.append(time.perf_counter())
            arrived.set()

    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    out = []
    datagram = _synthetic(1, 0, FrameLayout.V41)
    for _ in range(frames):
        arrived.clear()
        t0 = time.perf_counter()
        tx.sendto(datagram, rx.getsockname())
        arrived.wait(1.0)
        out.append(stamps[-1] - t0)
    thread.join(1.0)
    rx.close()
    tx.close()
    return out


def bench_loopback(
    frames: int, profile: str, multicast: bool
) -> tuple[list[float], list[float], dict[str, int]]:
    server = NatNetServer(
        profile="4.1" if profile == "4.1" else "3.1", multicast_group="239.255.42.97" if multicast else None
    )
    server.start()
    client = NatNetClient(
        "127.0.0.1",
        server.command_port,
        multicast_group="239.255.42.97" if multicast else None,
        data_port=server.data_port if multicast else None,
        interface="127.0.0.1",
    )
    client.start()
    try:
        client.wait_connected(5.0)
        deadline = time.monotonic() + 5.0
        while (not multicast and not server.clients) or client.clock_offset is None:
            if time.monotonic() > deadline:
                raise RuntimeError("client did not connect")
            time.sleep(0.01)
        body = [RigidBodyPose(1, "robot", (0.5, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0))]
        send_to_sample: list[float] = []
        stamped: list[float] = []
        for _ in range(frames):
            client.drain()
            t0 = time.monotonic()
            server.send_frame(body)
            if not client.wait_for_sample(1.0):
                continue
            t1 = time.monotonic()
            samples = client.drain()
            send_to_sample.append(t1 - t0)
            if samples and samples[-1].latency is not None:
                stamped.append(samples[-1].latency - server.faults.latency_s)
        return send_to_sample, stamped, client.drops
    finally:
        client.close()
        server.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000, help="frames per latency run (default 2000)")
    parser.add_argument(
        "--parse-calls", type=int, default=20000, help="calls per parse timing (default 20000)"
    )
    parser.add_argument("--repeats", type=int, default=7, help="repeats per parse timing (default 7)")
    args = parser.parse_args()
    console = Console()

    table = Table(title="NatNet parse cost (µs per frame, median of repeats)")
    for column in (
        "frame",
        "baseline: header + 1 RB unpack",
        "decode_frame",
        "reader path → samples",
        "ratio",
    ):
        table.add_column(column)
    for label, base, decode, full in bench_parse(args.parse_calls, args.repeats):
        table.add_row(label, f"{base:.2f}", f"{decode:.2f}", f"{full:.2f}", f"{full / base:.1f}×")
    console.print(table)

    table = Table(title=f"Loopback latency, send → sample available ({args.frames} frames)")
    for column in (
        "path",
        "median (µs)",
        "p99 (µs)",
        "ratio (median)",
        "stamp-based latency − knob, median (µs)",
        "drops",
    ):
        table.add_column(column)
    baseline = bench_udp_baseline(args.frames)
    base_median = statistics.median(baseline)
    table.add_row(
        "baseline: bare UDP datagram",
        f"{base_median * 1e6:.0f}",
        f"{_percentile(baseline, 99) * 1e6:.0f}",
        "1.0×",
        "-",
        "-",
    )
    for profile, multicast in (("4.1", False), ("3.1", False), ("4.1", True)):
        label = f"NatNet {profile} {'multicast' if multicast else 'unicast'}"
        try:
            times, stamped, drops = bench_loopback(args.frames, profile, multicast)
        except (OSError, RuntimeError) as exc:
            table.add_row(label, "-", "-", "-", "-", f"unavailable: {exc}")
            continue
        median = statistics.median(times)
        table.add_row(
            label,
            f"{median * 1e6:.0f}",
            f"{_percentile(times, 99) * 1e6:.0f}",
            f"{median / base_median:.1f}×",
            f"{statistics.median(stamped) * 1e6:.0f}" if stamped else "-",
            ", ".join(f"{k}={v}" for k, v in drops.items()) or "none",
        )
    console.print(table)
    _ = DropReason  # the drop counters printed above are keyed by DropReason values


if __name__ == "__main__":
    main()
