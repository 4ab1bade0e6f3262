"""TensorBoard event files of a training run: what TensorBoard's own reader finds, on resume too, and that a
missing package or a failing disk never stops the learner."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.system.learner import Learner
from minitaur_hil.system.tensorboard_log import TENSORBOARD_DIR, UPDATE_BLOCK, TensorBoardLog
from tests.helpers import make_learner, synthetic_episode

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def drive(learner: Learner, seqs: range, steps: int = 60) -> None:
    for seq in seqs:
        learner.accept("emu", seq, synthetic_episode(seq, steps=steps).to_envelope("h"))
        learner.update()
        learner.finish_episode_rows()


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of every event file in RUN/tensorboard, as TensorBoard itself reads the folder."""
    acc = event_accumulator.EventAccumulator(str(run / TENSORBOARD_DIR), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_episodes_and_update_blocks_are_what_the_csv_files_hold(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    drive(learner, range(6))
    learner.close()
    got = scalars(tmp_path / "run")

    rows = read_csv(tmp_path / "run" / "metrics.csv")
    assert [step for step, _ in got["episode/return"]] == [int(r["total_steps"]) for r in rows]
    assert np.allclose([v for _, v in got["episode/return"]], [float(r["return"]) for r in rows], rtol=1e-5)
    assert np.allclose(
        [v for _, v in got["episode/speed_m_s"]], [float(r["speed_m_s"]) for r in rows], rtol=1e-5
    )
    # synthetic episodes alternate time_limit and "fall" (not a watchdog reason: a trip): rates over the window
    ends = [r["end_reason"] for r in rows]
    trip = [sum(e != "time_limit" for e in ends[: i + 1]) / (i + 1) for i in range(len(ends))]
    assert np.allclose([v for _, v in got["episode/trip_rate"]], trip)
    assert [v for _, v in got["episode/fall_rate"]] == [0.0] * len(rows)

    updates = read_csv(tmp_path / "run" / "updates.csv")
    blocks = len(updates) // UPDATE_BLOCK
    assert blocks >= 2
    assert [step for step, _ in got["update/critic_loss"]] == [UPDATE_BLOCK * (b + 1) for b in range(blocks)]
    for tag in ("critic_loss", "alpha", "q1", "update_time_s"):
        want = [
            np.mean([float(u[tag]) for u in updates[b * UPDATE_BLOCK : (b + 1) * UPDATE_BLOCK]])
            for b in range(blocks)
        ]
        assert np.allclose([v for _, v in got[f"update/{tag}"]], want, rtol=1e-5), tag
    gap = np.array([v for _, v in got["update/entropy_minus_target"]])
    assert np.allclose(
        gap,
        np.array([v for _, v in got["update/entropy"]]) - [v for _, v in got["update/target_entropy"]],
        atol=1e-4,
    )


def test_a_resumed_run_adds_no_point_twice(tmp_path: Path) -> None:
    first = make_learner(tmp_path / "run")
    drive(first, range(3))
    first.checkpoint({})
    drive(first, range(3, 4))  # past the checkpoint: its rows are written, then the process "dies"
    first.close()
    resumed = make_learner(tmp_path / "run", resume=True)
    drive(resumed, range(4, 6))
    resumed.close()

    got = scalars(tmp_path / "run")
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    steps = [step for step, _ in got["episode/return"]]
    assert steps == sorted(set(steps)) == [int(r["total_steps"]) for r in rows]
    update_steps = [step for step, _ in got["update/critic_loss"]]
    assert len(update_steps) == len(set(update_steps))


def test_without_the_package_the_run_goes_on_with_its_csv(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # an import of it raises ImportError
    with caplog.at_level("INFO"):
        learner = make_learner(tmp_path / "run")
    assert learner.tensorboard is None and "pip install tensorboard" in caplog.text
    drive(learner, range(2))
    learner.close()
    assert len(read_csv(tmp_path / "run" / "metrics.csv")) == 2
    assert not (tmp_path / "run" / TENSORBOARD_DIR).exists()


class FullDisk:
    def __init__(self) -> None:
        self.closed = False

    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None:
        raise OSError(28, "No space left on device")

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True


def test_a_failing_write_turns_the_view_off_not_the_learner(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    assert learner.tensorboard is not None
    learner.tensorboard.close()
    disk = FullDisk()
    learner.tensorboard = TensorBoardLog(disk)
    drive(learner, range(3))
    assert disk.closed and not learner.tensorboard.active
    assert len(read_csv(tmp_path / "run" / "metrics.csv")) == 3  # the record goes on
    learner.close()


def test_turned_off_in_the_train_config(tmp_path: Path) -> None:
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.system.config import TrainConfig
    from minitaur_hil.system.rundir import RunDir
    from tests.helpers import SMALL_SAC

    train = TrainConfig(seed=3, sac=SMALL_SAC, torch_threads=1, tensorboard=False)
    learner = Learner(RunDir(tmp_path / "run").create(), load_robot_config(None), train)
    drive(learner, range(2))
    learner.close()
    assert learner.tensorboard is None and not (tmp_path / "run" / TENSORBOARD_DIR).exists()


class Recorder:
    def __init__(self) -> None:
        self.points: dict[str, list[tuple[int, float]]] = {}

    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None:
        self.points.setdefault(tag, []).append((global_step, scalar_value))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_rates_count_a_joint_limit_as_a_trip_and_a_tip_over_as_a_fall() -> None:
    writer = Recorder()
    view = TensorBoardLog(writer)
    for i, reason in enumerate(["time_limit", "joint_limit", "fall_tilt", "mocap_stale"]):
        view.episode({"total_steps": 500 * (i + 1), "return": 1.0, "end_reason": reason})
    last = {tag: points[-1][1] for tag, points in writer.points.items()}
    assert last["episode/fall_rate"] == 0.25 and last["episode/trip_rate"] == 0.5
    assert last["episode/joint_limit_rate"] == 0.25
    assert [s for s, _ in writer.points["episode/return"]] == [500, 1000, 1500, 2000]
