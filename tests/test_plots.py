"""``minitaur-hil plot``: the figures are written and hold the series they should (read back from the artists,
not from pixels)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("matplotlib")

from minitaur_hil.cli.main import app
from minitaur_hil.logs import channels
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.plots.curves import (
    end_reason_counts,
    episodes_figure,
    learning_figure,
    summary_figure,
    training_figure,
)
from minitaur_hil.plots.gait import gait_figure, read_leg_trace
from minitaur_hil.plots.runs import RunDataError, binned, load_run
from minitaur_hil.robot.gait_analysis import estimate_stance
from minitaur_hil.robot.legs import LegModel
from minitaur_hil.system.learner import EPISODE_COLUMNS, UPDATE_COLUMNS
from minitaur_hil.system.metrics import CsvLog

runner = CliRunner()


def make_run(root: Path, episodes: int, speed_gain: float, fall_every: int = 4) -> Path:
    """A run folder with the trainer's real CSV columns: 500-step episodes whose return and speed grow."""
    root.mkdir(parents=True)
    metrics = CsvLog(root / "metrics.csv", EPISODE_COLUMNS)
    updates = CsvLog(root / "updates.csv", UPDATE_COLUMNS)
    for k in range(1, episodes + 1):
        fell = k % fall_every == 0
        metrics.write({
            "episode": k, "collector": "local", "seq": k - 1, "steps": 500, "total_steps": 500 * k,
            "return": 10.0 * k, "speed_m_s": speed_gain * k, "end_reason": "fall_tilt" if fell else "time_limit",
            "terminated": int(fell), "updates": 500 * (k - 1), "alpha": 0.5, "entropy": 1.0,
        })  # fmt: skip
    for u in range(1, 500 * (episodes - 1) + 1, 50):
        updates.write({
            "update": u, "alpha": math.exp(-u / 5000), "entropy": 2.0 - u / 10000, "target_entropy": -8.0,
            "q1": 1.0, "q_pi": 1.0, "target_q": 1.0, "critic_loss": 0.1, "actor_loss": -1.0,
        })  # fmt: skip
    metrics.close()
    updates.close()
    evaluation = [
        {"env_steps": s, "mean": {"upright_speed_m_s": s / 100_000}}
        for s in (10_000, 20_000)
        if s <= 500 * episodes
    ]
    (root / "evaluation.json").write_text(json.dumps(evaluation), encoding="utf-8")
    return root


def line(ax, label: str):  # type: ignore[no-untyped-def]
    (found,) = [ln for ln in ax.lines if ln.get_label() == label]
    return found


def test_learning_curves_hold_the_bin_means_and_the_band_of_several_runs(tmp_path: Path) -> None:
    runs = [load_run(make_run(tmp_path / f"seed-{s}", 60, 0.01 * (s + 1))) for s in range(2)]
    fig = learning_figure(runs)
    speed_vs_steps = fig.axes[2]
    mean = line(speed_vs_steps, "training episodes (stochastic, all steps) (mean of 2 runs)")
    x = mean.get_xdata()
    edges = np.concatenate([[0.0], (x[:-1] + x[1:]) / 2, [2 * x[-1] - (x[-1] + x[-2]) / 2]])
    expected = np.mean([binned(r.steps, r.episodes["speed_m_s"], edges) for r in runs], axis=0)
    np.testing.assert_allclose(mean.get_ydata(), expected, rtol=1e-6)
    # Each seed is drawn thin (kept out of the legend), the paper's 0.32 m/s is marked, and evaluate's points.
    assert {ln.get_label() for ln in speed_vs_steps.lines} >= {
        "_training episodes (stochastic, all steps): seed-0",
        "_training episodes (stochastic, all steps): seed-1",
        "evaluated (mean of 2 runs)",
    }
    assert any(ln.get_ydata()[0] == pytest.approx(0.32) for ln in speed_vs_steps.lines)
    assert len(speed_vs_steps.collections) == 1  # the ±1 std band
    assert fig.axes[0].get_xlabel() == "control steps collected" and "m/s" in speed_vs_steps.get_ylabel()


def test_training_figure_places_updates_at_their_steps(tmp_path: Path) -> None:
    run = load_run(make_run(tmp_path / "run", 30, 0.01))
    fig = training_figure([run])
    alpha = line(fig.axes[0], "α")
    assert fig.axes[0].get_yscale() == "log"
    assert np.all(np.diff(alpha.get_ydata()[np.isfinite(alpha.get_ydata())]) < 0)  # α was made to fall
    target = line(fig.axes[1], "target entropy")
    assert np.nanmax(np.abs(target.get_ydata() + 8.0)) < 1e-9
    # Update u ran after episode k with 500 (k-1) updates done, at 500 k steps: the x axis is steps, not updates.
    assert run.updates["total_steps"][0] == pytest.approx(1000.0, abs=50)


def test_falls_and_end_reasons_are_counted_per_bin(tmp_path: Path) -> None:
    runs = [load_run(make_run(tmp_path / f"seed-{s}", 40, 0.01, fall_every=4)) for s in range(2)]
    starts, counts = end_reason_counts(runs, per=10)
    assert list(starts) == [0, 10, 20, 30]
    assert list(counts["fall_tilt"]) == [4, 6, 4, 6]  # episodes 4, 8 | 12, 16, 20 | ... over 2 runs
    assert all(counts["fall_tilt"] + counts["time_limit"] == 20)
    fig = episodes_figure(runs)
    assert len(fig.axes[1].patches) == 2 * 4  # two reasons, four bins


def test_summary_and_cli_write_every_figure_as_png_and_svg(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", 30, 0.01)
    assert summary_figure([load_run(run)]).axes[0].get_title() == "Episode return"
    out = tmp_path / "figs"
    result = runner.invoke(app, ["plot", str(run), "--out", str(out)])
    assert result.exit_code == 0, result.output
    for name in ("learning", "training", "episodes", "summary"):
        for kind in ("png", "svg"):
            assert (out / f"{name}.{kind}").stat().st_size > 1000
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_errors_name_the_file(tmp_path: Path) -> None:
    result = runner.invoke(app, ["plot", str(tmp_path)])
    assert result.exit_code == 2 and "no metrics.csv" in result.output
    assert runner.invoke(app, ["plot"]).exit_code == 2
    broken = tmp_path / "bad.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n garbage")
    result = runner.invoke(app, ["plot", "--episode", str(broken), "--out", str(tmp_path)])
    assert result.exit_code == 2 and "bad.mcap" in result.output
    with pytest.raises(RunDataError, match=r"no metrics\.csv"):
        load_run(tmp_path)


def write_trot_episode(
    path: Path, steps: int = 200, frequency_hz: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """An episode log whose /motors angles are a known trot; returns its swing and extension (T, 4)."""
    t = np.arange(steps + 1) / 50.0
    phase = np.array([0.0, np.pi, np.pi, 0.0])
    swing = 0.3 * np.sin(2 * np.pi * frequency_hz * t[:, None] + phase)
    extension = 2.0 + 0.3 * np.cos(2 * np.pi * frequency_hz * t[:, None] + phase - np.pi / 4)
    with EpisodeRecorder(path, fsync=False) as rec:
        rec.start_episode(0, t_ns=1)
        for k in range(steps + 1):
            q = LegModel.leg_pose_to_motor_angles(swing[k], extension[k])
            rec.log(channels.MOTORS, 2 + k * 20_000_000, {
                "episode": 0, "step": k, "q": q.tolist(), "qd": [0.0] * 8, "tau": [0.0] * 8,
                "temperature": [30.0] * 8, "fault": [0] * 8, "fresh": [True] * 8, "q_des": q.tolist(),
                "kp": [2.58] * 8, "kd": [0.0258] * 8,
            })  # fmt: skip
        rec.end_episode(
            {"terminated": False, "truncated": True, "end_reason": "time_limit"}, t_ns=3 + steps * 20_000_000
        )
    return swing, extension


def test_gait_figure_shows_the_logged_legs_and_their_stance(tmp_path: Path) -> None:
    swing, _ = write_trot_episode(tmp_path / "episodes")
    (log,) = sorted((tmp_path / "episodes").glob("*.mcap"))
    trace = read_leg_trace(log)
    np.testing.assert_allclose(trace.swing, swing, atol=1e-6)
    np.testing.assert_allclose(trace.t[:3], [0.0, 0.02, 0.04])
    stance = estimate_stance(trace.swing, trace.extension)
    duty = stance.mean(axis=0)
    assert np.all(
        (duty > 0.2) & (duty < 0.5)
    )  # toe going back while extended: a quarter to a half of a stride
    assert not np.any(stance[:, 0] & stance[:, 1])  # diagonal pairs alternate: FL and BL never both in stance
    fig = gait_figure(trace, start_s=1.0, seconds=2.0)
    fl = line(fig.axes[0], "front left")
    assert fl.get_xdata()[0] == pytest.approx(1.0) and fl.get_xdata()[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(fl.get_ydata(), swing[50:151, 0], atol=1e-6)
    assert len(fig.axes[2].collections) == 4  # one row of stance bars per leg
    result = runner.invoke(
        app, ["plot", "--episode", str(log), "--out", str(tmp_path / "g"), "--formats", "png"]
    )
    assert result.exit_code == 0 and (tmp_path / "g" / f"gait_{log.stem}.png").exists()
