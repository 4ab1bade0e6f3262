"""A run directory is used by one process at a time, holds only a run, and survives a crash's half-written CSV
line (issue 25: 2, 6, 7, 8). Real processes and real `train` runs in the emulator; nothing mocked."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.system.learner import EPISODE_COLUMNS
from minitaur_hil.system.metrics import CsvLog, drop_partial_line, read_csv
from minitaur_hil.system.run_lock import RunLock, RunLockedError
from tests.helpers import emulated_robot_toml, small_train_toml, wait_until

ROBOT_TOML = emulated_robot_toml("guards-emulated", 30)
TRAIN_TOML = small_train_toml(30)

runner = CliRunner()


def _files(tmp_path: Path) -> tuple[Path, Path]:
    robot, train = tmp_path / "robot.toml", tmp_path / "train.toml"
    robot.write_text(ROBOT_TOML)
    train.write_text(TRAIN_TOML)
    return robot, train


def _train_args(robot: Path, train: Path, run: Path, *extra: str) -> list[str]:
    return ["train", "--robot", str(robot), "--config", str(train), "--run-dir", str(run), "--sync", *extra]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# -- 2: one process per run directory ------------------------------------------------------------------------


def test_a_second_train_on_a_running_run_is_refused_naming_the_holder(tmp_path: Path) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    first = subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", *_train_args(robot, train, run, "--steps", "100000")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        wait_until(lambda: (run / "metrics.csv").is_file() and len(read_csv(run / "metrics.csv")) >= 1, 120)
        replay_before = sorted(p.name for p in (run / "replay").iterdir())
        second = runner.invoke(app, _train_args(robot, train, run, "--steps", "100000", "--resume"))
        assert second.exit_code == 2, second.output
        assert str(run) in second.output and f"pid {first.pid}" in second.output, second.output
        assert "one process per run directory" in second.output
        assert first.poll() is None  # the holder runs on, untouched
        assert not list((run / "episodes" / "damaged").glob("*"))  # no live log moved aside
        assert set(replay_before) <= {p.name for p in (run / "replay").iterdir()}
    finally:
        first.send_signal(signal.SIGTERM)
        _, err = first.communicate(timeout=120)
    assert first.returncode == 3, err.decode()
    # Its lock went with it: the run resumes.
    resumed = runner.invoke(app, _train_args(robot, train, run, "--steps", "1", "--resume"))
    assert resumed.exit_code == 0, resumed.output


def test_the_lock_is_released_when_its_holder_is_killed(tmp_path: Path) -> None:
    code = (
        "import sys, pathlib\nfrom minitaur_hil.system.run_lock import RunLock\n"
        f"RunLock(pathlib.Path({str(tmp_path)!r}), 'learn').acquire()\nprint('held', flush=True)\nsys.stdin.read()"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == b"held\n"
        with pytest.raises(RunLockedError, match=rf"pid {holder.pid} \(learn"):
            RunLock(tmp_path, "train").acquire()
    finally:
        holder.kill()  # kill -9: no clean-up of its own
        holder.wait(10)
    with RunLock(tmp_path, "train") as lock:
        assert lock.held
        with pytest.raises(RunLockedError):  # one holder at a time, in one process too
            RunLock(tmp_path, "collect").acquire()
    lock.release()  # idempotent
    assert not lock.held


# -- 7: a run directory holds a run, or nothing of one -------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda run: (run / "metrics.csv").write_text("when,what\n2026-01-01,someone's notes\n"),
        lambda run: (run / "episodes").write_text("a file"),
        lambda run: (run / "checkpoints").write_text("a file"),
        lambda run: (run / "config.toml").mkdir(),
    ],
    ids=["foreign-metrics", "episodes-is-a-file", "checkpoints-is-a-file", "config-is-a-folder"],
)
def test_a_run_dir_holding_something_else_is_refused_and_left_as_it_was(tmp_path: Path, make: object) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    make(run)  # type: ignore[operator]
    before = _tree(run)
    result = runner.invoke(app, _train_args(robot, train, run, "--steps", "30"))
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and "choose another --run-dir" in result.output.lower()
    assert _tree(run) == before  # nothing created: a rerun would not say "already holds a run"


def test_a_run_dir_that_is_a_file_is_refused(tmp_path: Path) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    run.write_text("not a folder")
    result = runner.invoke(app, _train_args(robot, train, run, "--steps", "30"))
    assert result.exit_code == 2 and "is a file, not a directory" in result.output, result.output


def test_learn_refuses_a_foreign_run_dir_too(tmp_path: Path) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "updates.csv").write_text("x\n1\n")
    result = runner.invoke(app, ["learn", "--robot", str(robot), "--config", str(train), "--run-dir", str(run),
                                 "--port", "58855"])  # fmt: skip
    assert result.exit_code == 2 and "no config.toml" in result.output, result.output
    assert _tree(run) == ["updates.csv"]


# -- 8: the seed's range, before anything is written ---------------------------------------------------------


@pytest.mark.parametrize("seed", ["99999999999999999999", "-1", str(2**32)])
def test_an_out_of_range_seed_is_a_usage_error_before_anything_is_written(tmp_path: Path, seed: str) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    result = runner.invoke(app, [*_train_args(robot, train, run, "--steps", "30"), "--seed", seed])
    assert result.exit_code == 2 and "--seed" in result.output, result.output
    assert not run.exists()


def test_an_out_of_range_seed_in_the_training_file_names_it(tmp_path: Path) -> None:
    robot, train = _files(tmp_path)
    train.write_text(f"seed = {2**40}\n" + TRAIN_TOML)
    run = tmp_path / "run"
    result = runner.invoke(app, _train_args(robot, train, run, "--steps", "30"))
    assert result.exit_code == 2 and "seed" in result.output and "Traceback" not in result.output
    assert not run.exists()


# -- 6: a CSV line cut by a crash is dropped, never glued to the next row ------------------------------------


def test_a_partial_last_line_is_dropped_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "metrics.csv"
    log = CsvLog(path, ("episode", "return", "end_reason"))
    log.write({"episode": 0, "return": 1.5, "end_reason": "time_limit"})
    log.close()
    with path.open("a") as fh:
        fh.write("1,2.25,ti")  # the crash came mid-line
    with caplog.at_level(logging.WARNING):
        log = CsvLog(path, ("episode", "return", "end_reason"))
    assert "metrics.csv" in caplog.text and "partial line" in caplog.text
    log.write({"episode": 1, "return": 3.0, "end_reason": "fall_tilt"})
    log.close()
    assert read_csv(path) == [
        {"episode": "0", "return": "1.5", "end_reason": "time_limit"},
        {"episode": "1", "return": "3", "end_reason": "fall_tilt"},
    ]
    assert drop_partial_line(path) == 0  # a whole file is left alone


def test_a_partial_line_with_no_newline_at_all_leaves_an_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "updates.csv"
    path.write_text("upd")
    assert drop_partial_line(path) == 3 and path.read_bytes() == b""


def test_reading_skips_a_glued_row_instead_of_shifting_columns(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "metrics.csv"
    path.write_text("a,b,c\n1,2,3\n4,5,67,8,9\n10,11,12\n")
    with caplog.at_level(logging.WARNING):
        rows = read_csv(path)
    assert [r["a"] for r in rows] == ["1", "10"] and "wrong number of fields" in caplog.text


def test_resume_after_a_crash_mid_line_keeps_one_row_per_episode(tmp_path: Path) -> None:
    robot, train = _files(tmp_path)
    run = tmp_path / "run"
    first = runner.invoke(app, _train_args(robot, train, run, "--steps", "60"))
    assert first.exit_code == 0, first.output
    rows = read_csv(run / "metrics.csv")
    for name in ("metrics.csv", "updates.csv"):  # as a kill -9 during a row's write leaves them
        text = (run / name).read_bytes()
        (run / name).write_bytes(
            text[: text.rstrip(b"\n").rfind(b"\n") + 1] + text.rstrip(b"\n").rsplit(b"\n")[-1][:7]
        )
    resumed = runner.invoke(app, _train_args(robot, train, run, "--steps", "120", "--resume"))
    assert resumed.exit_code == 0, resumed.output
    after = read_csv(run / "metrics.csv")
    assert all(len(r) == len(EPISODE_COLUMNS) and None not in r for r in after)
    # The cut row is gone (the crash took it); every other is whole, the new ones continue after them.
    assert [r["episode"] for r in after[: len(rows) - 1]] == [r["episode"] for r in rows[:-1]]
    assert len(after) > len(rows) - 1
    assert all(len(line.split(",")) == len(EPISODE_COLUMNS)
               for line in (run / "metrics.csv").read_text().splitlines())  # fmt: skip


def test_the_lock_file_names_its_holder_only_while_held(tmp_path: Path) -> None:
    with RunLock(tmp_path, "train"):
        assert f"pid {os.getpid()} (train" in (tmp_path / ".lock").read_text()
    assert (tmp_path / ".lock").read_text() == ""
