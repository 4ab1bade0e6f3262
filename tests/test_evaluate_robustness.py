"""Robustness evaluation in the emulator: pushes, the push sweep, terrains and randomised physics."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.config import RobotConfig, load_robot_config
from minitaur_hil.control.evaluation import PushSpec, push_response, run_policies
from minitaur_hil.control.opened_robot import OpenedRobot, open_robot
from minitaur_hil.control.robustness import push_sweep
from minitaur_hil.robot.gaits import Stand

pytest.importorskip("pybullet")
REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()


@pytest.fixture(scope="module")
def short() -> RobotConfig:
    config = load_robot_config(None)
    return config.model_copy(update={"episode": config.episode.model_copy(update={"max_steps": 250})})


@pytest.fixture(scope="module")
def session(short: RobotConfig) -> Iterator[OpenedRobot]:
    with open_robot(short) as robot:
        yield robot


def test_push_response_reads_recovery_and_drift() -> None:
    roll = np.concatenate([np.zeros(10), np.full(5, 0.3), np.zeros(10)])
    y = np.concatenate([np.zeros(10), np.linspace(0, 0.2, 5), np.full(10, 0.2)])
    recovery, drift = push_response(roll, np.zeros_like(roll), y, push_step=10, dt=0.02)
    assert recovery == pytest.approx(5 * 0.02) and drift == pytest.approx(0.2)
    # A gait that rocks 0.2 rad before the push has recovered once it rocks like that again.
    rocking = 0.2 * np.abs(np.sin(np.arange(25) * 0.9))
    rocking[10:13] = 0.45
    back, _ = push_response(rocking, np.zeros(25), y, push_step=10, dt=0.02)
    assert back == pytest.approx(3 * 0.02)
    tipped = np.concatenate([np.zeros(10), np.full(15, 0.4)])
    never, _ = push_response(tipped, np.zeros(25), y, push_step=10, dt=0.02)
    assert math.isnan(never)


def test_a_push_tilts_the_robot_and_it_recovers(short: RobotConfig, session: OpenedRobot) -> None:
    calm, pushed = (
        run_policies(short, [("stand", None, Stand())], 1, auto_reset=True, say=lambda _: None, session=session,
                     push=push)[0]
        for push in (None, PushSpec(10.0, at_s=2.0))
    )  # fmt: skip
    calm_roll = np.abs(calm.results[0].observations[:, 0]).max()
    pushed_roll = np.abs(pushed.results[0].observations[:, 0]).max()
    assert pushed_roll > 5 * calm_roll and pushed_roll > 0.1  # the push landed, sideways
    episode = pushed.episodes[0]
    assert not episode.fell and episode.push_force_n == 10.0
    assert 0.0 < episode.push_recovery_s < 3.0 and math.isfinite(episode.push_lateral_drift_m)


def test_the_sweep_finds_the_force_that_topples_a_standing_robot(short: RobotConfig) -> None:
    (trial,) = push_sweep(short, Stand(), start_n=10, step_n=10, max_n=60, trials=1, recover_s=1.5)
    # At the paper's soft walking gains a 20 N, 0.5 s push tips the standing robot past the 0.5 rad fall limit.
    assert trial.withstood_n == 10 and trial.fell_at_n == 20 and not trial.fell_before_push
    assert [f["fell"] for f in trial.forces] == [False, True]
    # In the paper's terms (issue 22.5): 10 N held 0.5 s at every 1 ms physics step is 5 N·s, and a push
    # applied once per 20 ms control step (cleared by pybullet after each physics step) must say 200 N for that.
    w = trial.withstood
    assert w is not None and (w.sim_dt_s, w.control_dt_s) == (0.001, 0.02)
    assert w.impulse_n_s == pytest.approx(5.0) and w.paper_equivalent_n == pytest.approx(200.0)
    assert trial.to_dict()["withstood"]["paper_equivalent_n"] == pytest.approx(200.0)
    with pytest.raises(ValueError, match="emulator"):
        push_sweep(load_robot_config(REPO / "examples" / "bench_robot.toml"), Stand())


def test_randomised_physics_differs_per_episode_and_a_terrain_runs(policy_file: Path) -> None:
    args = ["evaluate", "--policy", str(policy_file), "--episodes", "2", "--max-steps", "60", "--json",
            "--deterministic-start"]  # fmt: skip
    plain = json.loads(runner.invoke(app, args).stdout)[0]["per_episode"]
    assert plain[0]["mechanical_energy_j"] == plain[1]["mechanical_energy_j"]  # lockstep: identical repeats
    randomized = runner.invoke(app, [*args, "--randomize", "--seed", "3"])
    assert randomized.exit_code == 0, randomized.output
    episodes = json.loads(randomized.stdout)[0]["per_episode"]
    assert episodes[0]["mechanical_energy_j"] != episodes[1]["mechanical_energy_j"]
    slope = runner.invoke(app, [*args[:-1], "--terrain", "blocks:10"])
    assert slope.exit_code == 0, slope.output


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--terrain", "lava:3"], "--terrain"),
        (["--robot", str(REPO / "examples" / "bench_robot.toml"), "--push", "50"], "emulator only"),
    ],
)
def test_robustness_options_refuse_what_cannot_run(policy_file: Path, extra: list[str], message: str) -> None:
    result = runner.invoke(app, ["evaluate", "--policy", str(policy_file), *extra])
    assert result.exit_code == 2 and message in result.output, result.output


def test_push_sweep_through_the_cli(policy_file: Path) -> None:
    args = ["evaluate", "--policy", str(policy_file), "--push-sweep", "--push-step", "30", "--push-max", "60"]
    result = runner.invoke(app, [*args, "--push-trials", "1", "--json"])
    assert result.exit_code == 0, result.output
    (doc,) = json.loads(result.stdout)
    (trial,) = doc["trials"]
    assert trial["forces"][0]["force_n"] == 30 and "held N" in result.stderr
    words = " ".join(result.stderr.split())
    assert "paper N" in words and "(sim dt 1 ms, control dt 20 ms)" in words


def test_a_single_push_is_reported_in_the_papers_terms(policy_file: Path) -> None:
    """Issue 22.5: the force, its impulse, the physics and control steps, and the paper-style equivalent."""
    args = ["evaluate", "--policy", str(policy_file), "--episodes", "1", "--max-steps", "150", "--push", "30"]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code in (0, 3), result.output
    (doc,) = json.loads(result.stdout)
    assert doc["push"] == {"force_n": 30.0, "duration_s": 0.5, "sim_dt_s": 0.001, "control_dt_s": 0.02,
                           "impulse_n_s": 15.0, "paper_equivalent_n": pytest.approx(600.0)}  # fmt: skip
    words = " ".join(result.stderr.split())
    assert "30 N for 0.5 s at every 1 ms physics step = 15 N·s; paper-style 600 N" in words
