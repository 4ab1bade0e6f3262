"""The distributed system as real processes: one learner, two emulated collectors, kill -9 of a collector,
and a collector with another config refused."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.system.spool import Inbox
from tests.helpers import TRAIN_TOML, free_port_base, wait_until

ROBOT_TOML = """
name = "dist-emulated"
mode = "emulator"
[episode]
max_steps = {steps}
[gains]
stand_ramp_s = 0.2
[safestop]
damping_s = 0.1
"""


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "minitaur_hil", *args]


@pytest.fixture
def setup(tmp_path: Path) -> dict[str, object]:
    robot = tmp_path / "robot.toml"
    robot.write_text(ROBOT_TOML.format(steps=30))
    train = tmp_path / "train.toml"
    train.write_text(TRAIN_TOML)
    return {"robot": robot, "train": train, "port": free_port_base(), "tmp": tmp_path}


def learner_proc(s: dict[str, object], resume: bool = False) -> subprocess.Popen[bytes]:
    args = ["learn", "--robot", str(s["robot"]), "--config", str(s["train"]), "--port", str(s["port"]),
            "--run-dir", str(Path(str(s["tmp"])) / "learner")]  # fmt: skip
    return subprocess.Popen(
        cli(*args, *(["--resume"] if resume else [])), stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )


def collector_proc(
    s: dict[str, object], cid: str, episodes: int, robot: Path | None = None
) -> subprocess.Popen[bytes]:
    args = ["collect", "--robot", str(robot or s["robot"]), "--id", cid, "--episodes", str(episodes),
            "--port", str(s["port"]), "--run-dir", str(Path(str(s["tmp"])) / cid)]  # fmt: skip
    return subprocess.Popen(cli(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen[bytes]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.communicate(timeout=60)[0].decode()


def listening(port: int) -> bool:
    """Whether something accepts connections on 127.0.0.1:``port`` (the learner's episode socket)."""
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


def received(s: dict[str, object]) -> dict[str, list[int]]:
    inbox = Inbox(Path(str(s["tmp"])) / "learner" / "replay")
    out: dict[str, list[int]] = {}
    for cid, seq in inbox._seen:
        out.setdefault(cid, []).append(seq)
    return {k: sorted(v) for k, v in out.items()}


@pytest.mark.slow
def test_two_collectors_feed_one_learner(setup: dict[str, object]) -> None:
    learner = learner_proc(setup)
    try:
        a, b = collector_proc(setup, "emu-a", 3), collector_proc(setup, "emu-b", 3)
        out_a, out_b = a.communicate(timeout=240)[0].decode(), b.communicate(timeout=240)[0].decode()
        assert a.returncode == 0, out_a
        assert b.returncode == 0, out_b
        # Read-only while the learner runs (an Inbox would sweep the learner's temporary files).
        replay = Path(str(setup["tmp"])) / "learner" / "replay"
        wait_until(lambda: len(list(replay.glob("*.msgpack"))) >= 6, 30, what="the learner to store all 6")
    finally:
        out = stop(learner)
    assert learner.returncode == 0, out
    assert received(setup) == {"emu-a": [0, 1, 2], "emu-b": [0, 1, 2]}
    inbox = Inbox(Path(str(setup["tmp"])) / "learner" / "replay")
    first = {}
    for position in range(len(inbox)):
        env = inbox.read(position)
        if env["seq"] == 0:
            first[env["collector_id"]] = env["action"]
    assert not np.array_equal(first["emu-a"], first["emu-b"])  # two robots never explore identically


@pytest.mark.slow
def test_collector_kill9_then_restart_delivers_spool(setup: dict[str, object]) -> None:
    tmp = Path(str(setup["tmp"]))
    # The learner is away: the collector spools.
    c = collector_proc(setup, "emu-k", 50)
    state = tmp / "emu-k" / "collector-emu-k.json"
    wait_until(
        lambda: state.exists() and json.loads(state.read_text())["next_seq"] >= 2,
        180,
        what="two spooled episodes",
        interval_s=0.1,
    )
    os.kill(c.pid, signal.SIGKILL)
    c.wait(10)
    spooled = sorted(int(p.stem) for p in (tmp / "emu-k" / "spool" / "emu-k").glob("*.msgpack"))
    assert len(spooled) >= 2 and spooled[:2] == [0, 1]
    learner = learner_proc(setup)
    try:
        c = collector_proc(setup, "emu-k", 1)
        out_c = c.communicate(timeout=240)[0].decode()
        assert c.returncode == 0, out_c
    finally:
        out = stop(learner)
    assert learner.returncode == 0, out
    got = received(setup)["emu-k"]
    assert got == list(
        range(len(spooled) + 1)
    )  # every spooled episode, then the new one; no gap, no duplicate
    assert not list((tmp / "emu-k" / "spool" / "emu-k").glob("*.msgpack"))


@pytest.mark.slow
def test_collector_with_other_config_is_refused(setup: dict[str, object]) -> None:
    other = Path(str(setup["tmp"])) / "other.toml"
    other.write_text(ROBOT_TOML.format(steps=31))
    learner = learner_proc(setup)
    try:
        wait_until(
            lambda: listening(int(str(setup["port"]))), 60, what="the learner to listen", interval_s=0.05
        )
        c = collector_proc(setup, "emu-x", 2, robot=other)
        out_c = c.communicate(timeout=120)[0].decode()
    finally:
        stop(learner)
    assert c.returncode == 2, out_c
    assert "refused" in out_c and "config hash" in out_c
    assert received(setup) == {}
