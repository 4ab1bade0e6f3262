"""``minitaur-hil stand`` and ``walk`` through the CLI, against the built-in emulator (lockstep)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app

pytest.importorskip("pybullet")
REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()

FAST = """
[gains]
stand_ramp_s = 0.1
[safestop]
damping_s = 0.1
"""


@pytest.fixture(scope="module")
def fast_robot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("robot") / "fast.toml"
    path.write_text(FAST, encoding="utf-8")
    return path


def test_help_states_units_and_defaults() -> None:
    stand = runner.invoke(app, ["stand", "--help"])
    walk = runner.invoke(app, ["walk", "--help"])
    assert stand.exit_code == 0 and "Seconds" in stand.output and "pybullet emulator" in stand.output
    assert walk.exit_code == 0 and "--auto-reset" in walk.output and "--policy" in walk.output


def test_stand_in_the_emulator(fast_robot: Path) -> None:
    result = runner.invoke(app, ["stand", "--robot", str(fast_robot), "--duration", "0.3"])
    assert result.exit_code == 0, result.output
    assert "pre-flight check" in result.output and "stand ended: time_limit" in result.output


def test_walk_auto_reset(fast_robot: Path, policy_file: Path) -> None:
    args = ["walk", "--robot", str(fast_robot), "--policy", str(policy_file), "--episodes", "2"]
    result = runner.invoke(app, [*args, "--max-steps", "5", "--auto-reset"])
    assert result.exit_code in (0, 3), result.output
    # Counted from 0 like every prompt (the loop itself runs them past the smoothing schedule).
    assert "Episode 0 ended" in result.output and "Episode 1 ended" in result.output
    assert "2 episode(s)" in result.output


def test_walk_prompt_enter_then_stop(fast_robot: Path, policy_file: Path) -> None:
    args = ["walk", "--robot", str(fast_robot), "--policy", str(policy_file), "--episodes", "3"]
    result = runner.invoke(app, [*args, "--max-steps", "3"], input="\ns\n")
    assert result.exit_code in (0, 3), result.output
    assert "press Enter for episode 1" in result.output and "press Enter for episode 2" in result.output
    assert "Episode 2 ended" not in result.output  # 's' stopped before the third


def test_auto_reset_refused_on_hardware(policy_file: Path) -> None:
    robot = REPO / "examples" / "bench_robot.toml"
    result = runner.invoke(app, ["walk", "--robot", str(robot), "--policy", str(policy_file), "--auto-reset"])
    assert result.exit_code == 2 and "emulator only" in result.output


def test_bad_config_names_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nfall_roll_rad = 9.0\n", encoding="utf-8")
    result = runner.invoke(app, ["stand", "--robot", str(bad)])
    assert result.exit_code == 2 and "safety.fall_roll_rad" in result.output and "1.6" in result.output


def test_bad_policy_is_a_usage_error(fast_robot: Path, tmp_path: Path) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a policy")
    result = runner.invoke(app, ["walk", "--robot", str(fast_robot), "--policy", str(junk)])
    assert result.exit_code == 2 and "cannot load policy" in result.output


def test_rt_priority_is_ignored_in_lockstep(fast_robot: Path) -> None:
    result = runner.invoke(
        app, ["stand", "--robot", str(fast_robot), "--duration", "0.1", "--rt-priority", "10"]
    )
    assert result.exit_code == 0, result.output
    assert "ignored in lockstep" in result.output
