"""Rehearse the bench (issue 24.4): `minitaur-hil emulate` runs as its own process, in real time, and every
command runs against it through a robot file in hardware mode, over socketcand and NatNet UDP on loopback, as
on a robot: `stand`, `train` with a reset command between episodes, and the distributed pair `learn` +
`collect`. After each command the emulator's own motors say whether they were left disabled."""

from __future__ import annotations

import signal
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from minitaur_hil.emulator.control_channel import ControlClient
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox
from tests.helpers import free_port_base, start_emulator_process, wait_until

pytest.importorskip("pybullet")
pytestmark = pytest.mark.slow

TRAIN_TOML = """
torch_threads = 1
[sac]
hidden_sizes = [32, 32]
batch_size = 32
learning_starts = 40
replay_capacity = 5000
"""
#: What ends an episode when the timing fails (the shared 2-core CI machine, not the wiring): none may.
TIMING_TRIPS = {"can_timeout", "imu_timeout", "mocap_stale", "overrun_streak"}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "minitaur_hil", *args]


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The emulator process, the robot file it wrote for itself (with a CI machine's margins added) and its
    control channel."""
    tmp = tmp_path_factory.mktemp("bench")
    written = tmp / "written.toml"
    proc, info = start_emulator_process(
        "--can",
        "socketcand:127.0.0.1:0",
        "--natnet-port",
        "0",
        "--control-port",
        "0",
        "--write-robot",
        str(written),
    )
    doc = tomllib.loads(written.read_text())
    assert (
        doc["mode"] == "hardware"
        and doc["bus"]["spec"] == info["can"]
        and doc["mocap"]["url"] == info["natnet"]
    )
    # A loaded CI machine is slower than a robot's computer; the wiring and the workflow are under test here.
    doc["bus"]["reply_timeout_s"] = 0.05
    doc["episode"] = {"max_steps": 40}
    doc["gains"] = {"stand_ramp_s": 0.2}
    doc["safestop"] = {"damping_s": 0.1}
    doc["safety"] = {"can_timeout_cycles": 20, "imu_timeout_s": 0.5, "mocap_max_age_s": 0.5,
                     "overrun_streak": 1000}  # fmt: skip
    robot = tmp / "robot.toml"
    robot.write_text(tomli_w.dumps(doc))
    host, port = info["control"].rsplit(":", 1)
    train = tmp / "train.toml"
    train.write_text(TRAIN_TOML)
    try:
        yield {
            "tmp": tmp, "robot": robot, "train": train, "info": info, "control": (host, int(port)),
            "reset": f"{sys.executable} -m minitaur_hil emulate reset --control {info['control']}",
        }  # fmt: skip
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def status(bench: dict[str, Any]) -> dict[str, Any]:
    with ControlClient(*bench["control"]) as client:
        return client.status()


def run(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        cli(*args), capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=timeout, check=False
    )


def test_stand_against_the_separate_emulator(bench: dict[str, Any]) -> None:
    with ControlClient(*bench["control"]) as client:
        client.reset()
        assert client.status()["held"]  # switched off and held in the start pose, as an operator would
    done = run("stand", "--robot", str(bench["robot"]), "--duration", "1")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "stand ended: time_limit" in done.stdout
    after = status(bench)
    assert not any(after["motors_enabled"]) and not after["held"]  # parked, and let go when it was enabled


def test_sigterm_mid_stand_leaves_the_motors_disabled(bench: dict[str, Any]) -> None:
    with ControlClient(*bench["control"]) as client:
        client.reset()
    proc = subprocess.Popen(cli("stand", "--robot", str(bench["robot"]), "--duration", "600"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)  # fmt: skip
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith(b"standing:"):
            break
    wait_until(lambda: any(status(bench)["motors_enabled"]), 30, what="the motors enabled")
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == 3 and "stand ended: operator_stop" in out, out
    assert not any(status(bench)["motors_enabled"])


def test_train_against_the_separate_emulator_with_a_reset_command(bench: dict[str, Any]) -> None:
    run_dir = bench["tmp"] / "train-run"
    with ControlClient(*bench["control"]) as client:
        client.reset()
    done = run("train", "--robot", str(bench["robot"]), "--config", str(bench["train"]), "--run-dir",
               str(run_dir), "--steps", "200", "--reset-command", bench["reset"])  # fmt: skip
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    assert "pre-flight failed" not in out and "reset command failed" not in out, out
    rows = read_csv(run_dir / "metrics.csv")
    assert len(rows) >= 5 and int(rows[-1]["total_steps"]) >= 200
    assert int(rows[-1]["updates"]) == int(rows[-1]["total_steps"]) - 40  # learning ran, UTD 1
    assert not TIMING_TRIPS & {r["end_reason"] for r in rows}, [r["end_reason"] for r in rows]
    assert out.count("reset command done") >= len(rows) - 1  # no person pressed Enter
    assert len(Inbox(run_dir / "replay")) == len(rows)
    logs = sorted((run_dir / "episodes").glob("*.mcap"))
    assert len(logs) == len(rows) and not list((run_dir / "episodes").glob("*.part"))
    # One plain line per episode, as a log file gets it (stdout here is a pipe).
    assert sum(line.startswith("ep ") and "| steps " in line for line in done.stdout.splitlines()) == len(
        rows
    )
    assert not any(status(bench)["motors_enabled"])


def test_learn_and_collect_against_the_separate_emulator(bench: dict[str, Any]) -> None:
    port = free_port_base()
    learner_dir, collector_dir = bench["tmp"] / "learner", bench["tmp"] / "collector"
    learner = subprocess.Popen(
        cli("learn", "--robot", str(bench["robot"]), "--config", str(bench["train"]), "--port", str(port),
            "--run-dir", str(learner_dir)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        with ControlClient(*bench["control"]) as client:
            client.reset()
        done = run("collect", "--robot", str(bench["robot"]), "--id", "bench-1", "--episodes", "3", "--port",
                   str(port), "--run-dir", str(collector_dir), "--reset-command", bench["reset"])  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        assert "reset command failed" not in done.stdout + done.stderr
        wait_until(lambda: len(Inbox(learner_dir / "replay")) == 3, 60, what="3 episodes at the learner")
        assert not any(status(bench)["motors_enabled"])
        assert len(list((collector_dir / "episodes" / "bench-1").glob("*.mcap"))) == 3
    finally:
        learner.send_signal(signal.SIGTERM)
        out = learner.communicate(timeout=60)[0].decode()
    assert learner.returncode in (0, 3), out


def test_the_shipped_bench_file_names_emulates_default_addresses() -> None:
    from minitaur_hil.cli.emulate import DEFAULT_CONTROL_PORT, DEFAULT_NATNET_PORT, DEFAULT_SOCKETCAND_PORT
    from minitaur_hil.config import load_robot_config

    path = Path(__file__).resolve().parent.parent / "examples" / "emulated_bench.toml"
    config = load_robot_config(path)
    assert config.mode == "hardware" and config.bus.spec == f"socketcand:127.0.0.1:{DEFAULT_SOCKETCAND_PORT}"
    assert config.mocap.url == f"natnet://127.0.0.1:{DEFAULT_NATNET_PORT}"
    assert f"127.0.0.1:{DEFAULT_CONTROL_PORT}" in (path.parent.parent / "README.md").read_text()
