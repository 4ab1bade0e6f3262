"""The schedules behind `train` under crashes: an episode is durable before anything waits on it, and a run
resumed after a crash in the middle of a training continues the interrupted schedule bit for bit.

Synthetic episodes (fixed data, whatever the weights), so a difference can only come from the schedule: which
updates run on which replay contents, in which order.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.config import load_robot_config
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.learner_process import LearnerHungError, LearnerProcess
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.schedules import OverlapSide, SyncSide
from minitaur_hil.system.trainer import TrainerError
from tests.helpers import SMALL_SAC, synthetic_episode

pytest.importorskip("torch")

ROBOT = load_robot_config(None)
# Many updates per episode (UTD 20: 800 for the second one), so that a training is still running when the
# next episode arrives; two learner threads, so that the update runs split in two halves end to end.
TRAIN = TrainConfig(seed=3, sac={**SMALL_SAC, "utd_ratio": 20}, torch_threads=2, policy_snapshot_steps=30)
DETERMINISTIC = ("episode", "seq", "total_steps", "updates", "alpha", "entropy", "critic_loss", "actor_loss")


def envelope(seq: int) -> dict[str, object]:
    return synthetic_episode(seq).to_envelope("h")


def stored_files(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "replay").glob("*.msgpack"))


def table(root: Path) -> list[tuple[str, ...]]:
    return [tuple(row[c] for c in DETERMINISTIC) for row in read_csv(root / "metrics.csv")]


def same_weights(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if k != "meta")


def overlap(root: Path, resume: bool = False) -> OverlapSide:
    return OverlapSide(RunDir(root).create(), ROBOT, TRAIN, resume, "h")


def finish_and_compare(
    side: OverlapSide, root: Path, straight: tuple[Path, dict[str, np.ndarray]], more: tuple[int, ...]
) -> None:
    """Submit the episodes ``more``, end, and check the run equals the uninterrupted one."""
    try:
        for seq in more:
            side.submit("emu", seq, envelope(seq), 0.0)
        side.end(complete=False, cfg_hash="h")
        _, weights = side.process.current_weights()
    finally:
        side.close()
    straight_root, straight_weights = straight
    assert same_weights(weights, straight_weights)
    assert table(root) == table(straight_root)  # every episode's row, once, with the same learner state
    assert sorted(p.name for p in (root / "policy").glob("steps_*.npz")) == sorted(
        p.name for p in (straight_root / "policy").glob("steps_*.npz")
    )


@pytest.fixture(scope="module")
def straight_overlap(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("straight") / "run"
    side = overlap(root)
    try:
        for seq in range(4):
            side.submit("emu", seq, envelope(seq), 0.0)
        side.end(complete=False, cfg_hash="h")
        _, weights = side.process.current_weights()
    finally:
        side.close()
    return root, weights


def test_overlap_stores_an_episode_while_the_last_one_trains_and_a_learner_crash_loses_none(
    tmp_path: Path, straight_overlap: tuple[Path, dict[str, np.ndarray]]
) -> None:
    root = tmp_path / "run"
    side = overlap(root)
    seen: list[tuple[bool, int]] = []
    wait = side._wait

    def observed_wait() -> list[dict[str, object]]:
        seen.append((side.process.training, len(stored_files(root))))
        return wait()

    side._wait = observed_wait  # type: ignore[method-assign]
    for seq in range(3):  # from episode 1 on, 800 updates owed: each training runs on past the next episode
        side.submit("emu", seq, envelope(seq), 0.0)
    # Each episode was on disk before the parent waited for the training on the one before it.
    assert seen == [(False, 1), (True, 2), (True, 3)]
    assert side.process.store("emu", 3, envelope(3)) and side.process.training
    assert side.process._train_reply is None  # answered between two gradient steps, before the training ended
    side.process._process.kill()  # the learner dies in the middle of the training on episode 2
    side.process._process.join()
    side.close()
    assert len(stored_files(root)) == 4

    back = overlap(root, resume=True)
    assert (back.process.owed_at_start, back.process.stored_at_start) == (20 * 30, 1)
    assert back.process.counters["episodes"] == 4  # nothing lost, nothing ingested twice
    finish_and_compare(back, root, straight_overlap, more=())


def test_overlap_resumes_exactly_after_the_parent_stored_an_episode_and_died(
    tmp_path: Path, straight_overlap: tuple[Path, dict[str, np.ndarray]]
) -> None:
    root = tmp_path / "run"
    side = overlap(root)
    for seq in range(2):
        side.submit("emu", seq, envelope(seq), 0.0)
    assert side.process.store("emu", 2, envelope(2)) and side.process.training
    side.process._conn.close()  # the parent dies while episode 1 trains: the child ends where it is
    side.process._process.join(30)
    assert side.process._process.exitcode == 0

    back = overlap(root, resume=True)
    assert back.process.stored_at_start == 1
    finish_and_compare(back, root, straight_overlap, more=(3,))


def test_sync_resume_after_a_crash_in_training_runs_that_training_before_the_next_episode(
    tmp_path: Path,
) -> None:
    def sync(root: Path, resume: bool = False) -> SyncSide:
        return SyncSide(RunDir(root).create(), ROBOT, TRAIN, resume, "h")

    straight = sync(tmp_path / "straight")
    for seq in range(3):
        straight.submit("emu", seq, envelope(seq), 0.0)
    _, after_2 = straight.weights_for_next("h")[0]
    straight.submit("emu", 3, envelope(3), 0.0)
    _, after_3 = straight.weights_for_next("h")[0]
    straight.close()

    root = tmp_path / "crashed"
    side = sync(root)
    for seq in range(2):
        side.submit("emu", seq, envelope(seq), 0.0)
    side.learner.store("emu", 2, envelope(2))  # stored, then killed during its training: no checkpoint
    side.learner.close()

    back = sync(root, resume=True)
    (_, resumed_after_2), rows = back.weights_for_next("h")
    assert same_weights(resumed_after_2, after_2)  # the next episode runs the weights it would have
    assert [row["episode"] for row in rows] == [2]
    back.submit("emu", 3, envelope(3), 0.0)
    assert same_weights(back.weights_for_next("h")[0][1], after_3)
    back.close()
    assert table(root) == table(tmp_path / "straight")


@pytest.mark.parametrize("schedule", ["sync", "overlap"])
def test_an_episode_already_stored_is_refused_not_silently_dropped(tmp_path: Path, schedule: str) -> None:
    from minitaur_hil.system.schedules import open_learner_side

    side = open_learner_side(schedule, RunDir(tmp_path / "run").create(), ROBOT, TRAIN, False, "h")  # type: ignore[arg-type]
    try:
        side.submit("emu", 0, envelope(0), 0.0)
        with pytest.raises(TrainerError, match="already stored"):
            side.submit("emu", 0, envelope(0), 0.0)
    finally:
        side.close()


def test_a_training_that_ends_during_collection_does_not_deadlock_the_next_store(tmp_path: Path) -> None:
    """Paper-sized nets and episodes: the child's reply at the end of a training and the parent's next store
    are each more than a pipe buffer would hold if the reply carried the weights; sent at the same time,
    both sides would wait forever in send."""
    import threading

    train = TrainConfig(
        seed=0, torch_threads=1, sac={"hidden_sizes": [256, 256], "batch_size": 16, "learning_starts": 0}
    )
    side = OverlapSide(RunDir(tmp_path / "run").create(), ROBOT, train, False, "h")
    try:
        side.submit("emu", 0, synthetic_episode(0, steps=500).to_envelope("h"), 0.0)
        assert side.process._conn.poll(120)  # the training ended and replied while "collecting"
        done = threading.Event()
        worker = threading.Thread(
            target=lambda: (
                side.submit("emu", 1, synthetic_episode(1, steps=500).to_envelope("h"), 0.0),
                done.set(),
            ),
            daemon=True,
        )
        worker.start()
        worker.join(60)
        assert done.is_set(), "store and the training's reply deadlocked"
        assert side.process.counters["episodes"] == 2
    finally:
        if not done.is_set():
            side.process._process.kill()
        side.close()


# A hung learner is found out within this: generous for a learner that steps every few milliseconds here.
DEADLINE_S = 3.0


def overlap_with_deadline(root: Path, train: TrainConfig = TRAIN) -> OverlapSide:
    train = train.model_copy(update={"learner_timeout_s": DEADLINE_S})
    return OverlapSide(RunDir(root).create(), ROBOT, train, False, "h")


def hang(side: OverlapSide) -> None:
    """A real hang, with no code of ours involved: the learner process is stopped where it is."""
    os.kill(side.process._process.pid, signal.SIGSTOP)


def close_for_sure(side: OverlapSide) -> None:
    # The test's own cleanup: should the code under test wait on the stopped child (as it did before it had
    # deadlines, until the test's timeout), the child goes before close, which would wait on it again.
    if side.process._process.is_alive():
        side.process._process.kill()
    side.close()


@pytest.mark.timeout(180)
def test_a_learner_that_hangs_while_training_is_killed_at_the_next_store_and_the_parent_stores_the_episode(
    tmp_path: Path, straight_overlap: tuple[Path, dict[str, np.ndarray]]
) -> None:
    root = tmp_path / "run"
    side = overlap_with_deadline(root)
    try:
        for seq in range(2):
            side.submit("emu", seq, envelope(seq), 0.0)
        hang(side)  # during the training on episode 1 (600 updates), which has just begun
        with pytest.raises(LearnerHungError) as hung:
            side.submit("emu", 2, envelope(2), 0.0)
    finally:
        close_for_sure(side)
    assert hung.value.request == "store request (episode 2)" and hung.value.exit_code == 1
    message = str(hung.value)
    assert f"no progress for {DEADLINE_S:.0f} s" in message and "it was killed" in message, message
    assert "episode 2 is stored" in message and "--resume" in message and "\n" not in message, message
    assert side.process._process.exitcode == -signal.SIGKILL
    # Episode 2 existed only in the parent (the child never read it): the parent stored it.
    assert len(stored_files(root)) == 3

    back = overlap(root, resume=True)
    assert back.process.stored_at_start == 1
    finish_and_compare(back, root, straight_overlap, more=(3,))


@pytest.mark.timeout(180)
def test_a_learner_that_hangs_in_a_training_is_killed_at_its_deadline_and_the_run_resumes_exactly(
    tmp_path: Path, straight_overlap: tuple[Path, dict[str, np.ndarray]]
) -> None:
    root = tmp_path / "run"
    side = overlap_with_deadline(root)
    try:
        for seq in range(3):
            side.submit("emu", seq, envelope(seq), 0.0)
        hang(side)  # during the training on episode 2, which has just begun
        with pytest.raises(LearnerHungError) as hung:
            side.end(complete=False, cfg_hash="h")
    finally:
        close_for_sure(side)
    assert hung.value.request == "train request"
    assert "every episode collected is stored: continue the run with --resume" in str(hung.value)
    assert hung.value.waited_s >= DEADLINE_S
    assert len(stored_files(root)) == 3

    back = overlap(root, resume=True)
    assert (back.process.owed_at_start, back.process.stored_at_start) == (20 * 30, 0)
    finish_and_compare(back, root, straight_overlap, more=(3,))


def test_a_wait_that_sees_progress_outlasts_the_deadline() -> None:
    """The deadline counts from the child's last sign of progress, not from the request: a training of any
    length that keeps stepping is waited for."""

    class Progress:
        value = 0

    process = LearnerProcess.__new__(LearnerProcess)
    process._progress = progress = Progress()
    process._timeout_s = 1.0
    stop = threading.Event()

    def steps() -> None:  # a child that steps ten times per deadline
        while not stop.wait(0.1):
            progress.value += 1

    stepper = threading.Thread(target=steps, daemon=True)
    stepper.start()
    try:
        started = time.monotonic()
        assert process._watched("train", "train request", lambda: stop.wait(3.0) or "done") == "done"
        assert time.monotonic() - started >= 3.0  # three deadlines long, and not taken for hung
    finally:
        stop.set()
        stepper.join()


@pytest.mark.timeout(180)
def test_a_store_bigger_than_the_pipe_holds_to_a_hung_learner_is_bounded_too(tmp_path: Path) -> None:
    """A paper-sized episode (500 steps, ~0.3 MB) does not fit the pipe's buffer: sending it to a learner that
    no longer reads blocks the parent in the send, before any reply could be waited for."""
    root = tmp_path / "run"
    train = TrainConfig(seed=3, sac=SMALL_SAC, torch_threads=1)  # UTD 1: a short training on resume
    side = overlap_with_deadline(root, train)
    try:
        hang(side)
        with pytest.raises(LearnerHungError) as hung:
            side.process.store("emu", 0, synthetic_episode(0, steps=500).to_envelope("h"))
    finally:
        close_for_sure(side)
    assert hung.value.request == "store request (episode 0)" and "episode 0 is stored" in str(hung.value)
    assert len(stored_files(root)) == 1

    back = OverlapSide(RunDir(root), ROBOT, train, True, "h")
    try:
        assert back.process.stored_at_start == 1
        back.end(complete=False, cfg_hash="h")
    finally:
        back.close()
    assert [row[:4] for row in table(root)] == [("0", "0", "500", str(500 - SMALL_SAC["learning_starts"]))]
