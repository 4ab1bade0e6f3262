"""The live view (issue 26.1): a Foxglove WebSocket client (the SDK's ws protocol, as Foxglove's "Open
connection" speaks it) connects to a running `stand --foxglove`, sees the logs' channels advertised and receives
the robot's messages; the loop's side never blocks; a bad address is a usage error."""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.logs import channels
from minitaur_hil.logs.live import LiveView, LiveViewError, parse_address

CLI = str(Path(sys.executable).with_name("minitaur-hil"))
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # the server's binary opcode for a message on a subscription


def test_addresses() -> None:
    assert parse_address("8765") == ("127.0.0.1", 8765)  # loopback unless a host is given
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address("[::1]:0") == ("::1", 0)
    for bad in ("", "host:", "x:70000", "eight"):
        with pytest.raises(LiveViewError, match="--foxglove"):
            parse_address(bad)


async def _watch(url: str, want: dict[str, int], timeout_s: float) -> tuple[set[str], dict[str, list[Any]]]:
    """Connect, subscribe to every advertised channel, collect decoded messages until ``want`` (count per
    topic) is met. Returns the advertised topics and the messages by topic."""
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        advertised: dict[int, dict[str, Any]] = {}
        by_subscription: dict[int, str] = {}
        got: dict[str, list[Any]] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(len(got.get(t, [])) < n for t, n in want.items()):
            frame = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in advertised]
                    advertised.update({c["id"]: c for c in new})
                    subscriptions = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                    by_subscription.update(
                        {s["id"]: advertised[s["channelId"]]["topic"] for s in subscriptions}
                    )
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                continue
            assert frame[0] == MESSAGE_DATA
            (subscription,) = struct.unpack_from("<I", frame, 1)
            topic = by_subscription[subscription]
            got.setdefault(topic, []).append(json.loads(frame[13:]))
        schemas = {c["topic"]: (c["schemaName"], c["encoding"]) for c in advertised.values()}
        for spec in channels.CHANNELS.values():  # the logs' own channels, schemas and encoding
            assert schemas[spec.topic] == (spec.schema_name, channels.MESSAGE_ENCODING)
        return {c["topic"] for c in advertised.values()}, got


def _started(process: subprocess.Popen[str]) -> str:
    assert process.stdout is not None
    for line in process.stdout:
        found = re.search(r"live view: (ws://[\d.]+:\d+)", line)
        if found:
            return found.group(1)
    raise AssertionError(f"no live view address printed; exit {process.wait()}")


@pytest.mark.timeout(180)
def test_a_foxglove_client_watches_a_running_stand() -> None:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    with subprocess.Popen(
        [CLI, "stand", "--foxglove", "0", "--duration", "6"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    ) as stand:  # fmt: skip
        try:
            url = _started(stand)
            topics, got = asyncio.run(
                _watch(url, {channels.MOTORS: 20, channels.ROBOT_SCENE: 5, channels.IMU: 5}, 60.0)
            )
        finally:
            output = stand.communicate(timeout=120)[0]
    assert stand.returncode == 0, output
    assert "stand ended: time_limit" in output
    assert topics == set(channels.TOPICS)
    motors = got[channels.MOTORS]
    assert all(len(m["q"]) == 8 and m["episode"] == 0 for m in motors)
    steps = [m["step"] for m in motors]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # the held pose, step by step
    for topic, messages in got.items():  # each as the channel's schema says
        validator = jsonschema.Draft202012Validator(channels.CHANNELS[topic].schema)
        for message in messages:
            validator.validate(message)
    (entity,) = got[channels.ROBOT_SCENE][-1]["entities"]
    assert len(entity["lines"]) == 4  # the four legs, standing


def test_the_loop_never_waits_on_a_slow_viewer() -> None:
    """A pump that cannot keep up (a slow viewer, a starved thread): the caller's side still returns at once,
    and what did not fit is counted, not queued without end."""
    with LiveView(port=0) as view:
        view._publish = lambda item: time.sleep(0.05)  # type: ignore[method-assign]
        start = time.perf_counter()
        for _ in range(2000):
            view.publish({channels.IMU: {}})
        elapsed = time.perf_counter() - start
        assert elapsed < 0.5, elapsed  # 2000 hand-overs; blocking on the pump would take 100 s
        assert 2000 - 256 - 2 <= view.drops <= 2000 - 256
        assert view.clients == 0
    view.close()  # closing twice is harmless


def test_a_port_in_use_or_a_bad_address_is_a_usage_error() -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["stand", "--foxglove", "no-port"])
    assert result.exit_code == 2 and "expected PORT or HOST:PORT" in result.output
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = runner.invoke(app, ["stand", "--foxglove", str(port)])
    assert result.exit_code == 2 and f"127.0.0.1:{port}: cannot serve there" in result.output


@pytest.mark.timeout(180)
def test_the_separate_emulator_shows_its_true_pose_and_legs() -> None:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    with subprocess.Popen(
        [CLI, "emulate", "--can", "virtual:live-view-test", "--no-natnet", "--control-port", "0",
         "--foxglove", "0", "--duration", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    ) as emulate:  # fmt: skip
        try:
            url = _started(emulate)
            _, got = asyncio.run(_watch(url, {channels.ROBOT_SCENE: 10, channels.BASE_POSE: 10}, 60.0))
        finally:
            emulate.terminate()
            emulate.communicate(timeout=60)
    z = [m["pose"]["position"]["z"] for m in got[channels.BASE_POSE]]
    assert all(0.1 < h < 0.3 for h in z)  # held in its start pose, standing
    (entity,) = got[channels.ROBOT_SCENE][-1]["entities"]
    toes_z = [s["pose"]["position"]["z"] for s in entity["spheres"]]
    assert len(toes_z) == 4 and all(abs(t) < 0.03 for t in toes_z)  # its feet on the ground
