"""Videos (issue 26.3): `render` replays a logged episode into an MP4 that decodes to one frame per step, and
`evaluate --video` records the same while it runs; a log with nothing to place the robot is a usage error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.config import load_robot_config
from minitaur_hil.control.evaluation import run_policies
from minitaur_hil.control.opened_robot import open_robot
from minitaur_hil.control.records import StepRecord
from minitaur_hil.logs import channels
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.robot.gaits import OpenLoopTrot

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")


def _frames(path: Path) -> tuple[tuple[int, int], list[np.ndarray]]:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    return (width, height), [np.frombuffer(f, dtype=np.uint8).reshape(height, width, 3) for f in reader]


def _trot_log(tmp_path: Path, steps: int) -> Path:
    """An episode log as the collector writes it: every step's messages at the step's log time."""
    config = load_robot_config(None)
    config = config.model_copy(update={"episode": config.episode.model_copy(update={"max_steps": steps})})
    recorder = EpisodeRecorder(tmp_path / "episodes", {}, {"config_hash": "test"}, fsync=False)
    recorder.start_episode(0, t_ns=1_000_000)

    def sink(record: StepRecord) -> None:
        for topic, message in record.to_messages().items():
            recorder.log(topic, 2_000_000 + 20_000_000 * record.step, message)

    with open_robot(config) as session:
        run_policies(config, [("trot", None, OpenLoopTrot())], 1, auto_reset=True, say=lambda _: None,
                     session=session, live=sink)  # fmt: skip
    recorder.end_episode({"steps": steps}, t_ns=10**12)
    recorder.close()
    return tmp_path / "episodes" / "000000.mcap"


@pytest.mark.timeout(300)
def test_render_writes_one_frame_per_logged_step(tmp_path: Path) -> None:
    log = _trot_log(tmp_path, 40)
    out = tmp_path / "trot.mp4"
    result = CliRunner().invoke(
        app, ["render", str(log), "--out", str(out), "--width", "320", "--height", "240"]
    )
    assert result.exit_code == 0, result.output
    assert "41 frames" in result.output
    size, frames = _frames(out)
    assert size == (320, 240) and len(frames) == 41  # s_0 … s_40
    assert all(f.std() > 10 for f in frames)  # a scene, not a blank frame
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0  # the legs moved


def test_a_log_without_poses_is_a_usage_error(tmp_path: Path) -> None:
    recorder = EpisodeRecorder(tmp_path, {}, {"config_hash": "test"}, fsync=False)
    recorder.start_episode(0, t_ns=1)
    recorder.log(channels.IMU, 2, {"episode": 0, "step": 0, "roll": 0.0, "pitch": 0.0})
    recorder.end_episode({"steps": 0}, t_ns=3)
    recorder.close()
    result = CliRunner().invoke(
        app, ["render", str(tmp_path / "000000.mcap"), "--out", str(tmp_path / "x.mp4")]
    )
    assert result.exit_code == 2 and "no /base_pose messages" in result.output
    assert not (tmp_path / "x.mp4").exists()
    result = CliRunner().invoke(
        app, ["render", str(tmp_path / "000000.mcap"), "--out", "x.mp4", "--width", "321"]
    )
    assert result.exit_code == 2


@pytest.mark.timeout(300)
def test_evaluate_records_a_video_while_it_runs(policy_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.mp4"
    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--policy",
            str(policy_file),
            "--episodes",
            "2",
            "--max-steps",
            "20",
            "--video",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    size, frames = _frames(out)
    assert size == (480, 360)
    assert len(frames) == 2 * 21  # both episodes, in order, every step


def test_frames_drawn_by_several_processes_are_the_ones_one_process_draws() -> None:
    from minitaur_hil.emulator.render import Still, _frames

    rng = np.random.default_rng(0)
    stills = [Still(np.array([0.01 * k, 0.0, 0.18]), np.array([0.0, 0.0, 0.0, 1.0]),
                    np.pi / 2 + rng.uniform(-0.4, 0.4, 8)) for k in range(23)]  # fmt: skip
    alone = list(_frames(stills, 64, 48, False, 1))
    shared = list(_frames(stills, 64, 48, False, 2))
    assert len(alone) == len(shared) == 23
    assert all(np.array_equal(a, b) for a, b in zip(alone, shared, strict=True))  # same frames, same order
