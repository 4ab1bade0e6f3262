"""A learner process that hangs (rather than dies) ends `train` at its deadline: a one-line error naming the
request it did not answer, exit 1, no traceback, every episode collected stored, and `--resume` continues the
run (issue 23.4). The hang is real: the learner is stopped with SIGSTOP, no code of ours involved. Before the
deadlines `train` waited on it for ever; the bounded waits below make that a failure instead."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox
from tests.helpers import wait_until

pytest.importorskip("torch")
pytest.importorskip("pybullet")

MAX_STEPS = 60
LEARNING_STARTS = 30
ROBOT_TOML = f"""
name = "hung-learner-emulated"
mode = "emulator"
[episode]
max_steps = {MAX_STEPS}
[gains]
stand_ramp_s = 0.2
[safestop]
damping_s = 0.1
"""
SAC_TOML = f"""
[sac]
hidden_sizes = [16, 16]
batch_size = 16
learning_starts = {LEARNING_STARTS}
replay_capacity = 5000
"""
DEADLINE_S = 5  # the hung run's; its learner steps every few milliseconds, and checkpoints in well under this


def _learner_pid(parent: int) -> int | None:
    """The learner process of `train` ``parent``: its child started by multiprocessing's spawn."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if ppid == parent and b"spawn_main" in (stat.parent / "cmdline").read_bytes():
                return int(stat.parent.name)
        except (OSError, IndexError, ValueError):
            continue  # a process that ended meanwhile
    return None


def _train(tmp_path: Path, config: str, *args: str) -> list[str]:
    robot, train = tmp_path / "robot.toml", tmp_path / f"train-{len(config)}.toml"
    robot.write_text(ROBOT_TOML)
    train.write_text(config)
    return [sys.executable, "-m", "minitaur_hil", "train", "--robot", str(robot), "--config", str(train),
            "--run-dir", str(tmp_path / "run"), *args]  # fmt: skip


@pytest.mark.slow
def test_a_hung_learner_ends_train_with_a_clear_error_and_the_run_resumes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    hung_config = f"torch_threads = 1\nlearner_timeout_s = {DEADLINE_S}\n{SAC_TOML}"
    proc = subprocess.Popen(
        _train(tmp_path, hung_config, "--steps", "100000"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        # The first episode is being collected, so the learner process has started (train waits for it).
        wait_until(lambda: (run / "episodes" / "000000.mcap.part").exists() or proc.poll() is not None, 180)
        learner = wait_until(lambda: _learner_pid(proc.pid), 30, what="the learner process")
        os.kill(learner, signal.SIGSTOP)
        out, err = (text.decode(errors="replace") for text in proc.communicate(timeout=120))
    finally:
        if proc.poll() is None:  # it hung: the learner goes with it (same process group)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, out + err
    assert "Traceback" not in out + err, out + err
    (error,) = (line for line in err.splitlines() if line.startswith("error:"))
    assert re.match(
        rf"error: the learner process \(minitaur-learner, pid {learner}\) hung: no answer to its \w+ request"
        rf".* and no progress for {DEADLINE_S} s \(waited \d+ s\); it was killed; ",
        error,
    ), error
    assert "continue the run with --resume" in error, error
    assert not _alive(learner)

    stored = len(Inbox(run / "replay"))
    assert stored >= 1  # the episode in hand when the learner hung too
    assert len(list((run / "episodes").glob("*.mcap"))) == stored  # each collected episode: its log, stored
    assert not list((run / "episodes").glob("*.part"))

    # With the default deadline (it is not part of the run's identity): at least one more episode.
    more = str(MAX_STEPS * (stored + 1))
    resumed = subprocess.run(
        _train(tmp_path, f"torch_threads = 1\n{SAC_TOML}", "--resume", "--steps", more),
        check=False, capture_output=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout.decode() + resumed.stderr.decode()
    rows = read_csv(run / "metrics.csv")
    total = len(Inbox(run / "replay"))
    assert total > stored
    # Every stored episode trained on once, in order, and every update its data owed made.
    assert [int(r["episode"]) for r in rows] == [int(r["seq"]) for r in rows] == list(range(total))
    assert int(rows[-1]["updates"]) == int(rows[-1]["total_steps"]) - LEARNING_STARTS
    assert len(list((run / "episodes").glob("*.mcap"))) == total


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
