"""End to end: `minitaur-hil train` in the emulator over CAN and NatNet, then `--resume` continues the counters."""

from __future__ import annotations

import itertools
import logging
import shutil
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox

ROBOT_TOML = """
name = "e2e-emulated"
mode = "emulator"
[episode]
max_steps = 40
[gains]
stand_ramp_s = 0.2
[safestop]
damping_s = 0.1
"""
TRAIN_TOML = """
torch_threads = 1
reward_scale = 10.0
[sac]
hidden_sizes = [64, 64]
batch_size = 32
learning_starts = 60
replay_capacity = 20000
"""


@pytest.mark.slow
@pytest.mark.parametrize("schedule", [["--sync"], []], ids=["sync", "overlap"])
def test_train_resume_in_emulator(tmp_path: Path, schedule: list[str]) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text(ROBOT_TOML)
    train = tmp_path / "train.toml"
    train.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    args = ["train", "--robot", str(robot), "--config", str(train), "--run-dir", str(run), *schedule]
    runner = CliRunner()
    first = runner.invoke(app, [*args, "--steps", "100"])
    assert first.exit_code == 0, first.output
    rows = read_csv(run / "metrics.csv")
    assert len(rows) >= 3 and int(rows[-1]["total_steps"]) >= 100
    steps_after_first = int(rows[-1]["total_steps"])
    updates_after_first = int(rows[-1]["updates"])
    assert updates_after_first == steps_after_first - 60  # UTD 1 after learning_starts
    assert all(int(r["stale_steps"]) == 0 for r in rows)  # every step had a fresh NatNet pose
    for name in ("config.toml", "calibration.toml", "checkpoints/latest.pt", "policy/latest.npz"):
        assert (run / name).is_file(), name
    assert len(list((run / "episodes").glob("[0-9][0-9][0-9][0-9][0-9][0-9].mcap"))) == len(rows)
    assert not list((run / "episodes").glob("*.part"))
    assert tomllib.loads((run / "config.toml").read_text())["robot"]["name"] == "e2e-emulated"

    again = runner.invoke(app, [*args, "--steps", "100"])
    assert again.exit_code == 2 and "--resume" in again.output

    resumed = runner.invoke(app, [*args, "--steps", "180", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    rows = read_csv(run / "metrics.csv")
    episodes = [int(r["episode"]) for r in rows]
    assert episodes == list(range(len(rows)))  # counted from 0 like the prompts; continued, none repeated
    assert int(rows[-1]["total_steps"]) >= 180
    assert int(rows[-1]["updates"]) == int(rows[-1]["total_steps"]) - 60
    versions = [int(r["policy_version"]) for r in rows if int(r["total_steps"]) > 60 + 40]
    if schedule:  # --sync: fresh weights every episode
        assert versions and all(b > a for a, b in itertools.pairwise(versions))
    else:  # overlapped: the weights of the training that ended before the episode began, never older
        assert (
            versions and all(b >= a for a, b in itertools.pairwise(versions)) and versions[-1] > versions[0]
        )
        assert all(b - a <= 1 for a, b in itertools.pairwise(versions))
    assert len(Inbox(run / "replay")) == len(rows)


@pytest.mark.slow
def test_prompted_resets_continue_rerun_preflight_and_stop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --auto-reset the trainer asks between episodes: Enter continues, r re-runs the pre-flight, s stops."""
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.system.config import load_train_config
    from minitaur_hil.system.trainer import train_in_process

    robot_file = tmp_path / "robot.toml"
    robot_file.write_text(ROBOT_TOML)
    train_file = tmp_path / "train.toml"
    train_file.write_text(TRAIN_TOML)
    answers = iter(["", "r", "", "s"])
    prompts: list[str] = []

    def fake_input(prompt: str = "") -> str:
        prompts.append(prompt)
        return next(answers)

    monkeypatch.setattr("builtins.input", fake_input)
    summary = train_in_process(
        load_robot_config(robot_file), load_train_config(train_file, total_steps=10_000), tmp_path / "run",
        auto_reset=False,
    )  # fmt: skip
    assert summary.stopped_by_operator
    assert summary.episodes == 3  # Enter after 1, r + Enter after 2, s after 3
    assert len(prompts) == 4 and all("Reset the robot" in p for p in prompts)
    assert "Episode 0 ended after 40 steps, time limit reached (truncated); return" in prompts[0]
    # One count everywhere: the prompts name episodes 0, 1, 2 and ask for the next; metrics.csv rows say the same.
    assert "press Enter for episode 1" in prompts[0] and "Episode 2 ended" in prompts[3]
    assert [int(r["episode"]) for r in read_csv(tmp_path / "run" / "metrics.csv")] == [0, 1, 2]


TINY_ROBOT_TOML = """
name = "resume-damage"
[episode]
max_steps = 10
[gains]
stand_ramp_s = 0.1
[safestop]
damping_s = 0.02
"""
TINY_TRAIN_TOML = """
torch_threads = 1
[sac]
hidden_sizes = [16, 16]
batch_size = 4
learning_starts = 5
replay_capacity = 1000
"""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """A finished one-episode run (checkpoint, replay, metrics, updates) and the `train` options that made it,
    less --run-dir."""
    root = tmp_path_factory.mktemp("tiny")
    (root / "robot.toml").write_text(TINY_ROBOT_TOML)
    (root / "train.toml").write_text(TINY_TRAIN_TOML)
    args = [
        "train",
        "--robot",
        str(root / "robot.toml"),
        "--config",
        str(root / "train.toml"),
        "--steps",
        "10",
    ]
    result = CliRunner().invoke(app, [*args, "--run-dir", str(root / "run")])
    assert result.exit_code == 0, result.output
    return root / "run", args


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


DAMAGE = {
    "checkpoint truncated": ("checkpoints/latest.pt", lambda b: b[: len(b) // 2]),
    "checkpoint garbage": ("checkpoints/latest.pt", lambda b: bytes(range(256)) * 20),
    "checkpoint empty": ("checkpoints/latest.pt", lambda b: b""),
    "config.toml not UTF-8": ("config.toml", lambda b: b"\xff\xfe" + b),
    "config.toml not TOML": ("config.toml", lambda b: b"run_config_hash = \n"),
    "metrics.csv not UTF-8": ("metrics.csv", lambda b: b + b"\xff\xfe,\n"),
    "metrics.csv of another program": ("metrics.csv", lambda b: b"a,b\n1,2\n"),
    "updates.csv not UTF-8": ("updates.csv", lambda b: b"\x80" + b),
}


@pytest.mark.slow
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_resume_with_a_damaged_file_names_it_exits_2_and_changes_nothing(
    tiny_run: tuple[Path, list[str]], tmp_path: Path, damage: str
) -> None:
    """Issue 14.13: each of these used to end `train --resume` with a traceback."""
    source, args = tiny_run
    run = tmp_path / "run"
    shutil.copytree(source, run)
    name, corrupt = DAMAGE[damage]
    (run / name).write_bytes(corrupt((run / name).read_bytes()))
    before = _files(run)
    result = CliRunner().invoke(app, [*args, "--run-dir", str(run), "--resume"], env={"COLUMNS": "2000"})
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit)  # a message, not a traceback
    text = " ".join(result.output.split())
    assert str(run / name) in text, text
    assert "Nothing was changed" in text or "are intact" in text
    assert _files(run) == before  # nothing already stored is lost or rewritten


@pytest.mark.slow
def test_resume_with_a_truncated_replay_file_leaves_it_out_and_goes_on(
    tiny_run: tuple[Path, list[str]], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A stored episode that cannot be read is left out of the rebuilt replay with a warning (the file is kept),
    and the checkpoint, whose sampling state belongs to the fuller replay, still restores the agent."""
    source, args = tiny_run
    run = tmp_path / "run"
    shutil.copytree(source, run)
    (stored,) = sorted((run / "replay").glob("*.msgpack"))
    damaged = stored.read_bytes()[:100]
    stored.write_bytes(damaged)
    with caplog.at_level(logging.WARNING):  # --sync: the learner's warnings are logged in this process
        result = CliRunner().invoke(app, [*args, "--run-dir", str(run), "--resume", "--sync"])
    assert result.exit_code == 0, result.output
    assert "done: 1 episodes, 10 steps, 5 updates" in " ".join(
        result.output.split()
    )  # the checkpoint's counters
    assert "stored episode 0" in caplog.text and "left out" in caplog.text
    assert "sampling order starts afresh" in caplog.text
    assert stored.read_bytes() == damaged


def test_a_training_config_that_is_not_utf8_is_a_configuration_error(tmp_path: Path) -> None:
    train = tmp_path / "train.toml"
    train.write_bytes(b"seed = 1  # \xff\n")
    result = CliRunner().invoke(app, ["train", "--config", str(train), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "not UTF-8" in " ".join(result.output.split()), result.output
    assert not (tmp_path / "run").exists()
