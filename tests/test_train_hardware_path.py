"""`train --robot FILE` on the hardware path, without hardware: socketcand to a real-time device-model robot on
a stand, NatNet mocap on loopback, a calibration file on disk (conftest's ``bench``). The same trainer as in
emulation, with the real-time clock, the operator's prompt and the MCAP writer process."""

from __future__ import annotations

from pathlib import Path

import pytest

from minitaur_hil.config import load_robot_config
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.trainer import TrainerError, train_in_process


@pytest.mark.slow
def test_train_on_the_hardware_path_asks_the_operator(
    bench: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with bench.open("a") as fh:
        fh.write("\n[episode]\nmax_steps = 20\n")
    robot = load_robot_config(bench)
    assert not robot.is_emulated
    train = TrainConfig(
        total_steps=1000, torch_threads=1, sac={"hidden_sizes": [32, 32], "learning_starts": 10}
    )
    with pytest.raises(TrainerError, match="emulator only"):
        train_in_process(robot, train, tmp_path / "refused", auto_reset=True)
    prompts: list[str] = []

    def operator(prompt: str = "") -> str:
        prompts.append(prompt)
        return "s"  # stop after the first episode

    monkeypatch.setattr("builtins.input", operator)
    summary = train_in_process(robot, train, tmp_path / "run", auto_reset=False)
    assert summary.stopped_by_operator and summary.episodes == 1
    assert len(prompts) == 1 and "Reset the robot" in prompts[0]
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    assert len(rows) == 1 and int(rows[0]["steps"]) >= 1
    (log,) = sorted((tmp_path / "run" / "episodes").glob("[0-9]*.mcap"))
    episode_log = read_episode(log)
    assert episode_log.counts.get("/motors", 0) >= 1 and episode_log.counts.get("/can", 0) > 0
    assert "mit_motor.dbc" in episode_log.attachments and "calibration.toml" in episode_log.attachments
