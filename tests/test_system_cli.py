"""The training system's commands: keys, configuration errors, CURVE required off loopback."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from minitaur_hil.cli.main import app

runner = CliRunner()


def test_keys_generate_and_allow(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    result = runner.invoke(app, ["keys", "generate", "robot-1", "--dir", str(keys)])
    assert result.exit_code == 0, result.output
    secret = keys / "robot-1.key_secret"
    assert (secret.stat().st_mode & 0o777) == 0o600
    again = runner.invoke(app, ["keys", "generate", "robot-1", "--dir", str(keys)])
    assert again.exit_code == 1 and "refusing to overwrite" in again.output
    allowed = tmp_path / "allowed"
    ok = runner.invoke(app, ["keys", "allow", str(keys / "robot-1.key"), "--allow-dir", str(allowed)])
    assert ok.exit_code == 0 and (allowed / "robot-1.key").is_file()
    junk = tmp_path / "junk.key"
    junk.write_text("not a key\n")
    bad = runner.invoke(app, ["keys", "allow", str(junk), "--allow-dir", str(allowed)])
    assert bad.exit_code == 2


def test_train_config_errors_name_the_field(tmp_path: Path) -> None:
    cfg = tmp_path / "train.toml"
    cfg.write_text("reward_scale = -1.0\n")
    result = runner.invoke(app, ["train", "--config", str(cfg), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "reward_scale" in result.output
    cfg.write_text("[sac]\nno_such_field = 1\n")
    result = runner.invoke(app, ["train", "--config", str(cfg), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "no_such_field" in result.output
    result = runner.invoke(app, ["train", "--env", "Pendulum-v1"])
    assert result.exit_code == 2 and "gymnasium:" in result.output


def test_resume_without_a_run_is_an_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "--run-dir", str(tmp_path / "empty"), "--resume"])
    assert result.exit_code == 2 and "nothing to resume" in result.output


def test_learner_off_loopback_needs_keys(tmp_path: Path) -> None:
    result = runner.invoke(app, ["learn", "--learner", "10.1.2.3", "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == 2 and "CURVE keys are required" in result.output
    result = runner.invoke(app, ["collect", "--learner", "10.1.2.3", "--run-dir", str(tmp_path / "c")])
    assert result.exit_code == 2 and "CURVE keys are required" in result.output


def test_auto_reset_refused_on_hardware(tmp_path: Path) -> None:
    robot = tmp_path / "bench.toml"
    calibration = Path(__file__).resolve().parent.parent / "calibration" / "example_bench.toml"
    robot.write_text(
        f'mode = "hardware"\ncalibration = "{calibration}"\n[bus]\nspec = "socketcand:127.0.0.1:1"\n'
        '[mocap]\nurl = "natnet://127.0.0.1"\n'
    )
    result = runner.invoke(
        app, ["train", "--robot", str(robot), "--auto-reset", "--run-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 2, result.output
    assert "emulator only" in result.output
