"""Benchmark: the control loop's timing with the Foxglove live view off, on with no viewer, and on with a client
subscribed to every channel (issue 26.1: the loop must not wait on a viewer).

Starts ``minitaur-hil emulate`` as its own process (real time, socketcand and NatNet on loopback, the bench
recipe), then runs ``stand`` in this process over its robot file for ``--seconds`` per condition, the three
conditions interleaved in each of ``--reps`` repetitions so drift on the machine falls on all of them. The
client is a Foxglove WebSocket client in a thread of this process (as Foxglove's "Open connection" would be,
on the same machine: the worst case for the loop's CPU). Prints per condition the median over repetitions of
the loop's software time p50/p99 (bus round trip + compute), jitter p99, overruns per 1000 cycles, and the
messages the view sent and dropped; and each p99 against the view-off p99 of the same repetition.

    python scripts/bench_live_view.py --seconds 10 --reps 3
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime import start_emulator

CONDITIONS = ("off", "on, no client", "on, client subscribed")


class Client:
    """A Foxglove ws client subscribed to every advertised channel, reading until stopped."""

    def __init__(self, url: str) -> None:
        self.url, self.messages = url, 0
        self._stop = threading.Event()
        self._subscribed = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()
        if not self._subscribed.wait(10.0):
            raise SystemExit("the client did not subscribe")

    async def _run(self) -> None:
        import websockets

        async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"]) as ws:
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in op["channels"]]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        self._subscribed.set()
                else:
                    self.messages += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def stand(robot_file: Path, control: str, seconds: float, condition: str) -> dict[str, float]:
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.opened_robot import open_robot
    from minitaur_hil.emulator.control_channel import ControlClient
    from minitaur_hil.logs.live import LiveView

    host, port = control.rsplit(":", 1)
    with ControlClient(host, int(port)) as channel:
        channel.reset()
    config = load_robot_config(robot_file)
    view = LiveView(port=0) if condition != "off" else None
    client = Client(view.url) if view is not None and condition == "on, client subscribed" else None
    try:
        with open_robot(config) as robot:
            result = ControlLoop(config, robot.io, robot.clock, sink=view).stand(duration_s=seconds)
    finally:
        if client is not None:
            client.close()
        if view is not None:
            view.close()
    t = result.timing
    return {
        "software p50 ms": t.software_p50 * 1e3,
        "software p99 ms": t.software_p99 * 1e3,
        "jitter p99 ms": t.jitter_p99 * 1e3,
        "overruns / 1000 cycles": 1000.0 * t.overruns / max(t.cycles, 1),
        "sent": float(view.sent if view is not None else 0),
        "dropped": float(view.drops if view is not None else 0),
        "client received": float(client.messages if client is not None else 0),
        "end is time_limit": float(result.reason.value == "time_limit"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="stand per condition and repetition, s")
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        robot_file = Path(tmp) / "bench.toml"
        emulator, addresses = start_emulator(robot_file)
        runs: dict[str, list[dict[str, float]]] = {c: [] for c in CONDITIONS}
        try:
            for rep in range(args.reps):
                for condition in CONDITIONS:
                    figures = stand(robot_file, addresses["control"], args.seconds, condition)
                    runs[condition].append(figures)
                    print(
                        f"rep {rep + 1} {condition}: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items())
                    )
        finally:
            emulator.terminate()
            emulator.wait(30)
    print(f"\nmedian of {args.reps} repetitions, {args.seconds:g} s stand each (200 Hz bus, 50 Hz records):")
    keys = list(runs["off"][0])
    print("| condition | " + " | ".join(keys) + " | p99 / off p99 |")
    print("|---" * (len(keys) + 2) + "|")
    for condition in CONDITIONS:
        medians = [statistics.median(r[k] for r in runs[condition]) for k in keys]
        ratio = statistics.median(
            r["software p99 ms"] / o["software p99 ms"]
            for r, o in zip(runs[condition], runs["off"], strict=True)
        )
        print(f"| {condition} | " + " | ".join(f"{m:.2f}" for m in medians) + f" | {ratio:.2f}× |")


if __name__ == "__main__":
    main()
