"""``minitaur-hil mocap status|echo|serve`` through the root app (typer's CliRunner) and as a subprocess."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.cli.mocap import mocap_app
from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_server import NatNetServer
from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.mocap.scripted import CirclingBody
from minitaur_hil.mocap.urls import open_source
from minitaur_hil.mocap.vicon import ViconSender
from tests.helpers import run_until_the_reader_leaves

runner = CliRunner()
SERVE = [sys.executable, "-m", "minitaur_hil", "mocap", "serve"]
ECHO_KEYS = {"frame", "body", "name", "pos", "quat", "tracked", "t_mocap", "t_local", "latency"}


@pytest.fixture
def server() -> Iterator[NatNetServer]:
    body = CirclingBody(4, "robot", radius_m=0.0, height_m=0.25)
    with NatNetServer(pose_provider=body, rate_hz=200.0) as srv:
        yield srv


def test_mocap_group_lists_its_commands() -> None:
    result = runner.invoke(app, ["mocap", "--help"])
    assert result.exit_code == 0
    for command in ("status", "echo", "serve"):
        assert command in result.output
    names = {c.callback.__name__ for c in mocap_app.registered_commands if c.callback is not None}
    assert names >= {"status", "echo", "serve"}


def test_echo_prints_count_jsonl_samples_with_the_documented_keys(server: NatNetServer) -> None:
    result = runner.invoke(
        app, ["mocap", "echo", "--source", server.url, "--format", "jsonl", "--count", "5"]
    )
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(lines) == 5
    for line in lines:
        assert set(line) >= ECHO_KEYS
        assert (line["body"], line["name"] or "robot", line["tracked"]) == (4, "robot", True)
        assert line["pos"] == pytest.approx([0.0, 0.0, 0.25], abs=1e-6)
        assert line["quat"] == pytest.approx([0.0, 0.0, 0.0, 1.0], abs=1e-6)
    frames = [line["frame"] for line in lines]
    assert frames == sorted(frames) and len(set(frames)) == 5


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def test_echo_reads_a_vicon_stream() -> None:
    port = _free_udp_port()
    sender = ViconSender(("127.0.0.1", port))
    body = CirclingBody(1, "quad", radius_m=0.0, height_m=0.5)
    stop = threading.Event()

    def stream() -> None:
        frame = 0
        while not stop.wait(0.01):
            frame += 1
            sender.send(frame, [body.vicon_object()])

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    try:
        result = runner.invoke(
            app, ["mocap", "echo", "--source", f"vicon://127.0.0.1:{port}", "--count", "3"]
        )
    finally:
        stop.set()
        thread.join()
        sender.close()
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [line["name"] for line in lines] == ["quad"] * 3
    assert lines[0]["pos"] == pytest.approx([0.0, 0.0, 0.5]) and lines[0]["latency"] is None


def test_echo_exit_codes_for_bad_urls_and_silence() -> None:
    assert runner.invoke(app, ["mocap", "echo", "--source", "http://x"]).exit_code == 2
    assert runner.invoke(app, ["mocap", "echo", "--source", "natnet://127.0.0.1:99999"]).exit_code == 2
    silent = f"natnet://127.0.0.1:{_free_udp_port()}"
    result = runner.invoke(app, ["mocap", "echo", "--source", silent, "--count", "1", "--timeout", "0.5"])
    assert result.exit_code == 1 and "timeout" in result.stderr


def test_status_shows_the_bodies_and_drop_counters(server: NatNetServer) -> None:
    result = runner.invoke(app, ["mocap", "status", "--source", server.url, "--duration", "1.0"])
    assert result.exit_code == 0, result.output
    assert "robot" in result.stdout and "drops: none" in result.stdout
    silent = f"natnet://127.0.0.1:{_free_udp_port()}"
    assert runner.invoke(app, ["mocap", "status", "--source", silent, "--duration", "0.5"]).exit_code == 1


def test_serve_streams_a_circling_body_to_a_client() -> None:
    proc = subprocess.Popen(
        [*SERVE, "--port", "0", "--data-port", "0", "--radius", "0.8", "--duration", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        assert url.startswith("natnet://127.0.0.1:")
        source = open_source(url)
        assert isinstance(source, NatNetClient)
        with source:
            assert source.wait_connected(10.0)
            samples: list[MocapSample] = []
            while len(samples) < 20:
                assert source.wait_for_sample(10.0)
                samples += source.drain()
        for s in samples:
            assert math.hypot(s.pos[0], s.pos[1]) == pytest.approx(0.8, abs=1e-5)
            assert s.pos[2] == pytest.approx(0.2, abs=1e-6) and s.tracked
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--radius", "nan"),
        ("--radius", "inf"),
        ("--radius", "-1"),
        ("--speed", "nan"),
        ("--speed", "-inf"),
    ],
)
def test_serve_refuses_non_finite_and_out_of_range_numbers(option: str, value: str) -> None:
    """Issue 25.11a: `--radius nan` was accepted and served NaN positions."""
    args = ["mocap", "serve", "--port", "0", "--data-port", "0", "--duration", "0.05"]
    result = runner.invoke(app, [*args, f"{option}={value}"])
    assert result.exit_code == 2, result.output
    assert option in result.output


@pytest.mark.parametrize("form", ["jsonl", "table"])
def test_echo_into_a_pipe_closed_early_exits_0_quietly(server: NatNetServer, form: str) -> None:
    """Issue 25.11b: `mocap echo ... | head -1` exited 1. Echo never stops by itself (no --count), so it
    certainly writes into the closed pipe; --timeout only bounds a failing run."""
    args = ["mocap", "echo", "--source", server.url, "--format", form, "--timeout", "60"]
    code, line, stderr = run_until_the_reader_leaves(args)
    assert line.strip()  # a sample (its name may still be unknown: model definitions come later)
    assert (code, stderr) == (0, "")
