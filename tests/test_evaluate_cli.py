"""``minitaur-hil evaluate`` through the CLI, against the built-in emulator (lockstep)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app

pytest.importorskip("pybullet")
REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()


def _json(stdout: str) -> list[dict]:  # type: ignore[type-arg]
    return json.loads(stdout)  # type: ignore[no-any-return]


def test_json_report_of_one_policy(policy_file: Path) -> None:
    args = ["evaluate", "--policy", str(policy_file), "--episodes", "2", "--max-steps", "30", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (
        "NaN" not in result.stdout and "Infinity" not in result.stdout
    )  # strict JSON: a missing number is null
    (report,) = _json(result.stdout)  # stdout holds only the JSON; the tables went to stderr
    assert report["per_episode"][0]["push_recovery_s"] is None  # no push: no recovery time
    assert report["episodes"] == 2 and len(report["per_episode"]) == 2
    episode = report["per_episode"][0]
    assert episode["steps"] == 30 and episode["end_reason"] == "time_limit" and not episode["fell"]
    assert set(episode["reward_terms"]) == {"forward", "accel", "roll", "front", "joint"}
    terms = episode["reward_terms"]
    assert episode["episode_return"] == pytest.approx(
        terms["forward"] - terms["accel"] - terms["roll"] - terms["front"] - terms["joint"]
    )
    assert report["fall_rate"] == 0.0 and report["end_reasons"] == {"time_limit": 2}
    assert 0.0 <= report["mean"]["upright_fraction"] <= 1.0
    assert "speed m/s" in result.stderr and "forward" in result.stderr


def test_every_snapshot_of_a_run_in_step_order(policy_file: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    for name in ("steps_0020000.npz", "steps_0010000.npz", "latest.npz"):
        shutil.copyfile(policy_file, run / "policy" / name)
    (run / "metrics.csv").write_text("episode,total_steps\n1,500\n2,21000\n", encoding="utf-8")
    args = [
        "evaluate",
        "--run-dir",
        str(run),
        "--checkpoints",
        "--episodes",
        "1",
        "--max-steps",
        "10",
        "--json",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    reports = _json(result.stdout)
    assert [r["env_steps"] for r in reports] == [10_000, 20_000, 21_000]
    assert [Path(r["policy"]).name for r in reports] == [
        "steps_0010000.npz",
        "steps_0020000.npz",
        "latest.npz",
    ]
    latest_only = runner.invoke(
        app, ["evaluate", "--run-dir", str(run), "--episodes", "1", "--max-steps", "5"]
    )
    assert (
        latest_only.exit_code == 0
        and "latest" in latest_only.output
        and "steps_0010000" not in latest_only.output
    )


def test_a_runs_policies_run_with_the_runs_own_robot_config(policy_file: Path, tmp_path: Path) -> None:
    import tomli_w

    from minitaur_hil.config import parse_robot_config

    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    shutil.copyfile(policy_file, run / "policy" / "latest.npz")
    robot = parse_robot_config({"episode": {"max_steps": 17}, "legs": {"swing_scale_rad": 0.4}})
    (run / "config.toml").write_text(
        tomli_w.dumps({"robot": robot.model_dump(mode="json", exclude_none=True)})
    )
    result = runner.invoke(app, ["evaluate", "--run-dir", str(run), "--episodes", "1", "--json"])
    assert result.exit_code == 0, result.output
    (report,) = _json(result.stdout)
    assert report["per_episode"][0]["steps"] == 17  # the run's episode length, not the default 500
    (run / "config.toml").write_text("not toml [")
    broken = runner.invoke(app, ["evaluate", "--run-dir", str(run)])
    assert broken.exit_code == 2 and "config.toml" in broken.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "exactly one of --policy"),
        (["--policy", "a.npz", "--run-dir", "runs/x"], "exactly one of --policy"),
        (["--policy", "a.npz", "--checkpoints"], "--checkpoints goes with --run-dir"),
        (["--run-dir", "/nonexistent/run"], "holds no exported policy"),
        (["--policy", "/nonexistent/policy.npz"], "no policy file at /nonexistent/policy.npz"),
        (["--policy", "a.npz", "--push", "50", "--push-at", "9.8"], "the push must end inside the episode"),
        (["--policy", "a.npz", "--push", "9000"], "less than or equal to 5000"),
    ],
)
def test_usage_errors_exit_2_with_a_message(args: list[str], message: str) -> None:
    result = runner.invoke(app, ["evaluate", *args])
    assert result.exit_code == 2 and message in result.output, result.output


def test_a_corrupt_policy_names_the_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 truncated")
    result = runner.invoke(app, ["evaluate", "--policy", str(junk)])
    assert result.exit_code == 2 and "cannot load policy" in result.output and "junk.npz" in result.output


def test_auto_reset_is_refused_on_hardware(policy_file: Path) -> None:
    robot = REPO / "examples" / "bench_robot.toml"
    result = runner.invoke(
        app, ["evaluate", "--robot", str(robot), "--policy", str(policy_file), "--auto-reset"]
    )
    assert result.exit_code == 2 and "emulator only" in result.output


def test_help_states_units_and_defaults() -> None:
    result = runner.invoke(app, ["evaluate", "--help"])
    assert result.exit_code == 0
    for needle in ("m/s", "0.3 rad", "Hz", "--checkpoints", "--json"):
        assert needle in result.output


# -- an evaluation that measures (issue 22.2) ------------------------------------------------------------------


def test_the_default_episodes_differ_reproducibly_and_deterministic_start_repeats_one(
    policy_file: Path,
) -> None:
    args = ["evaluate", "--policy", str(policy_file), "--episodes", "3", "--max-steps", "40", "--json"]
    first, again = (_json(runner.invoke(app, args).stdout)[0] for _ in range(2))
    energy = [e["mechanical_energy_j"] for e in first["per_episode"]]
    assert len(set(energy)) == 3  # three samples, not one episode thrice
    assert energy == [e["mechanical_energy_j"] for e in again["per_episode"]]  # the same three: seeded
    other_seed = _json(runner.invoke(app, [*args, "--seed", "5"]).stdout)[0]
    assert [e["mechanical_energy_j"] for e in other_seed["per_episode"]] != energy
    same = _json(runner.invoke(app, [*args, "--deterministic-start"]).stdout)[0]
    assert len({e["mechanical_energy_j"] for e in same["per_episode"]}) == 1
    mean, half = first["ci95"]["upright_speed_m_s"]
    speeds = [e["upright_speed_m_s"] for e in first["per_episode"]]
    assert mean == pytest.approx(sum(speeds) / 3) and half > 0
    assert first["end_reason_rates"] == {"time_limit": 1.0} and first["trip_rate"] == 0.0


def test_the_interval_is_students_t() -> None:
    from minitaur_hil.control.evaluation import interval95

    # n = 4, sd 1.2910 (ddof 1), t(0.975, 3) = 3.182: half-width 3.182 * 1.2910 / 2
    mean, half = interval95([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and half == pytest.approx(3.182 * 1.2909944 / 2, rel=1e-4)
    assert interval95([0.3])[1] != interval95([0.3])[1]  # one sample: no interval (NaN)
    assert interval95([0.2] * 5) == (0.2, 0.0)
    big = interval95(list(range(100)))
    assert big[1] == pytest.approx(1.96 * 29.0115 / 10, rel=1e-3)  # past 30 degrees of freedom: the normal's


def test_a_joint_limit_is_a_trip_and_a_tip_over_a_fall() -> None:
    from types import SimpleNamespace

    from minitaur_hil.control.evaluation import EvaluationReport

    ends = ["time_limit", "joint_limit", "fall_tilt", "roll_limit", "mocap_stale"]
    report = EvaluationReport("p", episodes=[SimpleNamespace(end_reason=e) for e in ends])  # type: ignore[misc]
    assert report.fall_rate == pytest.approx(2 / 5) and report.trip_rate == pytest.approx(2 / 5)
    assert report.end_reason_rates["joint_limit"] == pytest.approx(1 / 5)
