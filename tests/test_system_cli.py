"""The training system's commands: keys, configuration errors, CURVE required off loopback."""

from __future__ import annotations

from pathlib import Path

import pytest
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


# -- issue 14 -------------------------------------------------------------------------------------------------


def flat(output: str) -> str:
    """The output with rich's line wrapping undone."""
    return " ".join(output.split())


@pytest.mark.parametrize("bad", ["..", "a__b", "robot_", "../x"])
def test_collect_with_an_invalid_id_is_exit_2(tmp_path: Path, bad: str) -> None:
    result = runner.invoke(app, ["collect", "--id", bad, "--run-dir", str(tmp_path / "c"), "--episodes", "1"])
    assert result.exit_code == 2, result.output
    assert "collector id" in flat(result.output) and isinstance(result.exception, SystemExit)
    assert not (tmp_path / "c").exists()  # refused before anything was created


def test_default_collector_id_from_any_host_name() -> None:
    from minitaur_hil.system.collector_job import default_collector_id
    from minitaur_hil.system.spool import check_collector_id

    assert default_collector_id("robot1.lab") == "robot1.lab"  # a valid one stays as it is
    for host in ("..", "_bad__host_", "ünïcode", "", "-x-"):
        assert check_collector_id(default_collector_id(host))


def test_learner_host_that_is_not_an_address_is_exit_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """It used to pass the loopback check and bind all three ports on 0.0.0.0 without keys."""
    bound: list[object] = []
    monkeypatch.setattr("minitaur_hil.system.learner_job.serve_learner", lambda *a, **k: bound.append(a))
    monkeypatch.setattr("minitaur_hil.system.collector_job.run_collector", lambda *a, **k: bound.append(a))
    host = "127.0.0.1:1;0.0.0.0"
    result = runner.invoke(
        app, ["learn", "--learner", host, "--port", "57555", "--run-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 2, result.output
    assert "neither an IP address nor a host name" in flat(result.output)
    result = runner.invoke(app, ["collect", "--learner", host, "--run-dir", str(tmp_path / "c")])
    assert result.exit_code == 2 and "neither an IP address nor a host name" in flat(result.output)
    result = runner.invoke(app, ["learn", "--port", "65535", "--run-dir", str(tmp_path / "r")])
    assert result.exit_code == 2 and "--port" in result.output
    assert bound == []


def test_keys_allow_refuses_a_secret_key(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    assert runner.invoke(app, ["keys", "generate", "robot-1", "--dir", str(keys)]).exit_code == 0
    allowed = tmp_path / "allowed"
    result = runner.invoke(
        app, ["keys", "allow", str(keys / "robot-1.key_secret"), "--allow-dir", str(allowed)]
    )
    assert result.exit_code == 2 and "holds a secret key" in flat(result.output)
    assert not allowed.exists() or not list(allowed.iterdir())
