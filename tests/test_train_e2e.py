"""End to end: `minitaur-hil train` in the emulator over CAN and NatNet, then `--resume` continues the counters."""

from __future__ import annotations

import itertools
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
def test_train_resume_in_emulator(tmp_path: Path) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text(ROBOT_TOML)
    train = tmp_path / "train.toml"
    train.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    args = ["train", "--robot", str(robot), "--config", str(train), "--run-dir", str(run)]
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
    assert episodes == list(range(1, len(rows) + 1))  # the counters continue, none repeated
    assert int(rows[-1]["total_steps"]) >= 180
    assert int(rows[-1]["updates"]) == int(rows[-1]["total_steps"]) - 60
    versions = [int(r["policy_version"]) for r in rows if int(r["total_steps"]) > 60 + 40]
    assert versions and all(b > a for a, b in itertools.pairwise(versions))  # fresh weights every episode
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
    assert "Episode 0 ended after 40 steps" in prompts[0]
    assert len(read_csv(tmp_path / "run" / "metrics.csv")) == 3
