"""SIGHUP (a dropped ssh session, a closed terminal) parks the robot as SIGTERM does: the episode in progress ends
through SafeStop, is stored and trained on, and the command exits 3; its child processes outlive the hangup until
the parent has done so (issue 25.4). The hangup goes to the whole process group, as a terminal's does."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox
from tests.helpers import emulated_robot_toml, small_train_toml, wait_until

ROBOT_TOML = emulated_robot_toml("hangup-emulated", 150)
TRAIN_TOML = small_train_toml(30)


@pytest.fixture
def restore_sighup() -> Iterator[None]:
    before = signal.getsignal(signal.SIGHUP)
    yield
    signal.signal(signal.SIGHUP, before)


def test_sighup_sets_the_operator_flag_and_ends_the_run(restore_sighup: None) -> None:
    operator = OperatorStop()
    with operator.signals():
        os.kill(os.getpid(), signal.SIGHUP)
        assert operator.wait(5.0)
    assert operator.reason == "sighup" and operator.by_signal


def test_under_nohup_a_hangup_stays_ignored(restore_sighup: None) -> None:
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup does before it starts the command
    operator = OperatorStop()
    with operator.signals():
        os.kill(os.getpid(), signal.SIGHUP)
        assert not operator.wait(0.2)
    assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN


def _start(tmp_path: Path, *args: str) -> subprocess.Popen[bytes]:
    robot = tmp_path / "robot.toml"
    robot.write_text(ROBOT_TOML)
    return subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", *args, "--robot", str(robot)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip


def _hang_up(proc: subprocess.Popen[bytes]) -> str:
    os.killpg(proc.pid, signal.SIGHUP)  # the session's whole process group, children included
    return proc.communicate(timeout=120)[0].decode(errors="replace")


@pytest.mark.slow
def test_sighup_ends_train_through_the_safe_stop_and_keeps_the_episode(tmp_path: Path) -> None:
    train = tmp_path / "train.toml"
    train.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    # The default (overlapped) schedule: the learner is a child process that gets the hangup too.
    proc = _start(tmp_path, "train", "--config", str(train), "--run-dir", str(run), "--steps", "100000")
    try:
        # Mid-episode: the second episode's log is open and has grown past its header (the recorder flushes
        # every 0.5 s while the episode's steps run).
        part = run / "episodes" / "000001.mcap.part"
        wait_until(part.exists, 120)
        header = part.stat().st_size
        wait_until(lambda: not part.exists() or part.stat().st_size > header, 60)
    except BaseException:
        proc.kill()
        raise
    out = _hang_up(proc)
    assert proc.returncode == 3, out
    assert "operator stop (sighup)" in out and "Traceback" not in out, out
    rows = read_csv(run / "metrics.csv")
    stored = Inbox(run / "replay")
    # Every episode was stored, the interrupted one too (the learner child outlived the hangup); a row is
    # written once an episode is trained on, and the training owed at the stop runs on --resume. An episode
    # stopped before its first step (during the stand-up) has nothing to store, and says so.
    interrupted = "safety trip operator_stop" in out and "ended before its first step" not in out
    assert len(stored) == len(rows) + (1 if interrupted else 0) or rows[-1]["end_reason"] == "operator_stop"
    assert len(list((run / "episodes").glob("*.mcap"))) >= len(stored), out
    assert not list((run / "episodes").glob("*.part"))  # every log finished
    resumed = subprocess.run(
        [sys.executable, "-m", "minitaur_hil", "train", "--robot", str(tmp_path / "robot.toml"), "--config",
         str(train), "--run-dir", str(run), "--resume", "--steps", "1"],
        check=False, capture_output=True, timeout=120,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout.decode()
    rows = read_csv(run / "metrics.csv")
    assert len(rows) == len(stored)
    if interrupted:
        assert rows[len(stored) - 1]["end_reason"] == "operator_stop"
    assert int(rows[-1]["updates"]) == int(rows[-1]["total_steps"]) - 30


def test_sighup_ends_stand_through_the_safe_stop(tmp_path: Path) -> None:
    proc = _start(tmp_path, "stand", "--duration", "600")
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith(b"standing:"):
                break
    except BaseException:
        proc.kill()
        raise
    out = _hang_up(proc)
    assert proc.returncode == 3, out
    assert "stand ended: operator_stop" in out and "sighup" in out, out
    assert "SafeStop did not confirm" not in out
