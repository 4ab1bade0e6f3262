"""`train --env gymnasium:ID` writes the run directory a robot run has (issue 26.4): config.toml, metrics.csv,
updates.csv, policy/latest.npz and its snapshots; `evaluate --run-dir` scores its policies on their own task;
the run's identity is checked as a robot run's is."""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.rl.numpy_policy import NumpyPolicy

pytest.importorskip("torch")
pytest.importorskip("gymnasium")

SMALL = """
torch_threads = 1
policy_snapshot_steps = 500
[sac]
hidden_sizes = [32, 32]
batch_size = 64
learning_starts = 200
"""


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.timeout(600)
def test_a_gymnasium_run_has_a_robot_runs_directory(tmp_path: Path) -> None:
    run, config = tmp_path / "run", tmp_path / "small.toml"
    config.write_text(SMALL)
    runner = CliRunner()
    args = ["train", "--env", "gymnasium:Pendulum-v1", "--steps", "1200", "--run-dir", str(run),
            "--config", str(config)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = tomllib.loads((run / "config.toml").read_text())
    assert doc["env"] == "gymnasium:Pendulum-v1" and doc["train"]["total_steps"] == 1200
    assert len(doc["run_config_hash"]) == 16
    episodes = _rows(run / "metrics.csv")
    assert [int(float(r["episode"])) for r in episodes] == list(range(6))  # 200-step episodes
    assert float(episodes[-1]["total_steps"]) == 1200
    updates = _rows(run / "updates.csv")
    assert len(updates) == 1200 - 200 + 1  # one per step from learning_starts on
    assert [int(r["update"]) for r in updates] == list(range(1, len(updates) + 1))
    assert all(np.isfinite(float(r["critic_loss"])) for r in updates)
    policies = sorted(p.name for p in (run / "policy").iterdir())
    assert policies == ["latest.npz", "steps_0000500.npz", "steps_0001000.npz"]
    latest = NumpyPolicy.load(run / "policy" / "latest.npz")
    assert latest.obs_dim == 3 and latest.action_spec["high"] == [2.0]
    action = latest.env_action(np.zeros(3, dtype=np.float32))
    assert action.shape == (1,) and -2.0 <= float(action[0]) <= 2.0  # rescaled to Pendulum's torque

    result = runner.invoke(
        app, ["evaluate", "--run-dir", str(run), "--checkpoints", "--episodes", "2", "--json"]
    )
    assert result.exit_code == 0, result.output
    reports = json.loads(result.stdout[result.stdout.index("[") :])
    assert [r["env_steps"] for r in reports] == [500, 1000, 1200]
    assert all(len(r["returns"]) == 2 and r["mean_return"] < 0 for r in reports)  # Pendulum's costs

    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "already holds a run: pass --resume" in again.output
    other = runner.invoke(app, [*args, "--seed", "5", "--resume"])
    assert other.exit_code == 2 and "belongs to a run with config hash" in other.output
