"""The two training schedules of `train`, behind one interface the trainer's episode loop drives.

* ``sync`` (the paper's Algorithm 1, ``--sync``): collect an episode, then train on it, in one process; the
  next episode runs the weights that training produced.
* ``overlap`` (the default): the learner runs in a process of its own (:mod:`system.learner_process`) and
  trains on episode k while episode k+1 is collected; each episode runs the weights of the training that
  finished before it started (one episode behind ``sync``). Same UTD accounting, same files.

In both, an episode is stored durably (fsynced) before :meth:`LearnerSide.submit` waits on anything, and a
resumed run first finishes the training the interrupted one owed, so that it continues the same schedule.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.episode_loop import TrainerError

Schedule = Literal["overlap", "sync"]
Weights = tuple[int, dict[str, np.ndarray]]

__all__ = ["LearnerSide", "OverlapSide", "Schedule", "SyncSide", "open_learner_side"]


def _refuse_duplicate(run_root: object, collector_id: str, seq: int) -> TrainerError:
    # The episode index comes from the stored episodes' count: a duplicate means the two disagree, and going
    # on would silently drop every episode collected from here.
    return TrainerError(
        f"episode {seq} of {collector_id!r} is already stored in {run_root}; the run's counters and its "
        "stored episodes disagree, so new episodes would be lost: stopping",
        ExitCode.FAILURE,
    )


class LearnerSide(Protocol):
    learning_starts: int
    waited_s: float  # how long collection waited for the learner

    @property
    def counters(self) -> dict[str, int]:
        """episodes, env_steps, updates, policy_version, ... as the learner last reported them."""
        ...

    def weights_for_next(self, cfg_hash: str) -> tuple[Weights, list[dict[str, Any]]]:
        """The weights the next episode runs, and metrics rows that became ready meanwhile."""
        ...

    def submit(
        self, collector_id: str, seq: int, envelope: dict[str, Any], wall_s: float
    ) -> list[dict[str, Any]]:
        """Store an episode durably and train on it (or start to); returns the metrics rows now ready."""
        ...

    def end(self, complete: bool, cfg_hash: str) -> list[dict[str, Any]]:
        """After the last episode of this invocation: the rows still owed; ``complete`` = the run's steps are in."""
        ...

    def close(self) -> None: ...


class _ResumeRows:
    """Metrics rows of the training a resume reran, handed out with the next answer to the trainer."""

    _rows: list[dict[str, Any]]

    def _ready(self, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        ready, self._rows = self._rows + rows, []
        return ready


class SyncSide(_ResumeRows):
    """The learner in this process: accept, train, checkpoint, one after the other."""

    def __init__(self, run: Any, robot: RobotConfig, train: TrainConfig, resume: bool, cfg_hash: str) -> None:
        from minitaur_hil.system.learner import Learner

        self.cfg_hash = cfg_hash
        self.run_root = run.root
        self.learner = Learner(run, robot, train, resume=resume)
        self.learning_starts = int(self.learner.sac_cfg.learning_starts)
        self.waited_s = 0.0
        # Killed while training on the last stored episode: that training first, so that the next episode
        # runs the weights it would have run.
        try:
            self._rows = self._train(0.0) if self.learner.updates_owed() else []
        except BaseException:
            self.learner.close()
            raise

    @property
    def counters(self) -> dict[str, int]:
        return self.learner.counters

    def weights_for_next(self, cfg_hash: str) -> tuple[Weights, list[dict[str, Any]]]:
        return self.learner.export_weights(cfg_hash), self._ready([])

    def submit(
        self, collector_id: str, seq: int, envelope: dict[str, Any], wall_s: float
    ) -> list[dict[str, Any]]:
        if not self.learner.store(collector_id, seq, envelope):
            raise _refuse_duplicate(self.run_root, collector_id, seq)
        self.learner.ingest_stored()
        return self._ready(self._train(wall_s))

    def _train(self, wall_s: float) -> list[dict[str, Any]]:
        learner = self.learner
        started = time.monotonic()
        learner.update()
        update_s = time.monotonic() - started
        self.waited_s += update_s
        learner.snapshot_policy_if_due(self.cfg_hash)
        rows = learner.finish_episode_rows(wall_s=wall_s, update_s=update_s)
        learner.checkpoint({"trainer": "in_process"})
        return rows

    def end(self, complete: bool, cfg_hash: str) -> list[dict[str, Any]]:
        if self.learner.counters["updates"]:
            self.learner.export_weights(cfg_hash)  # policy/latest.npz is the policy after the last update
        return self._ready([])

    def close(self) -> None:
        self.learner.close()


class OverlapSide(_ResumeRows):
    """The learner in its own process, training while the next episode is collected."""

    def __init__(self, run: Any, robot: RobotConfig, train: TrainConfig, resume: bool, cfg_hash: str) -> None:
        from minitaur_hil.system.learner_process import LearnerProcess

        self.run_root = run.root
        self.process = LearnerProcess(Path(run.root), robot, train, resume=resume, cfg_hash=cfg_hash)
        self.learning_starts = int(train.sac_config().learning_starts)
        self.waited_s = 0.0
        self._rows: list[dict[str, Any]] = []
        try:
            self._resume_schedule()
        except BaseException:
            self.process.close()
            raise

    def _resume_schedule(self) -> None:
        process = self.process
        if process.counters["updates"]:
            process.current_weights()  # a resumed run: the weights the next episode runs, as it would have
        if process.owed_at_start:
            process.start_train()  # ... while the training owed for the last ingested episode runs again
        if process.stored_at_start:
            # An episode stored during that training, before the stop: ingested and trained on after it, as
            # the interrupted run would have; the next episode runs the weights of the training just ended.
            self._rows += self._wait()
            process.ingest()
            process.start_train()

    @property
    def counters(self) -> dict[str, int]:
        return self.process.counters

    def _wait(self) -> list[dict[str, Any]]:
        started = time.monotonic()
        rows = self.process.wait_train()
        self.waited_s += time.monotonic() - started
        return rows

    def weights_for_next(self, cfg_hash: str) -> tuple[Weights, list[dict[str, Any]]]:
        if self.process.weights is not None:
            return self.process.weights, self._ready([])
        # No trained weights yet: the first episode past learning_starts waits for the first training.
        rows = self._ready(self._wait())
        if self.process.weights is not None:
            return self.process.weights, rows
        return self.process.current_weights(), rows

    def submit(
        self, collector_id: str, seq: int, envelope: dict[str, Any], wall_s: float
    ) -> list[dict[str, Any]]:
        # Durable first (the child stores it between two gradient steps of the training still running), so
        # that a crash of either process while it trains loses no episode.
        if not self.process.store(collector_id, seq, envelope):
            raise _refuse_duplicate(self.run_root, collector_id, seq)
        rows = self._wait()  # the training on the previous episode
        self.process.ingest()
        self.process.start_train(wall_s)
        return self._ready(rows)

    def end(self, complete: bool, cfg_hash: str) -> list[dict[str, Any]]:
        rows = self._wait()
        if complete:
            self.process.finish()
        return self._ready(rows)

    def close(self) -> None:
        self.process.close()


def open_learner_side(
    schedule: Schedule, run: Any, robot: RobotConfig, train: TrainConfig, resume: bool, cfg_hash: str
) -> LearnerSide:
    if schedule == "sync":
        return SyncSide(run, robot, train, resume, cfg_hash)
    if schedule == "overlap":
        return OverlapSide(run, robot, train, resume, cfg_hash)
    raise ValueError(f"schedule must be 'overlap' or 'sync', got {schedule!r}")
