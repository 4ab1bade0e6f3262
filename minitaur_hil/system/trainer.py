"""`minitaur-hil train` in one process: the paper's Algorithm 1 on the robot or the built-in emulator.

Per iteration: collect one episode with the current stochastic policy (uniform random until
``learning_starts``), park the robot safely (the loop's SafeStop), hand the episode to the learner (durable
replay, rewards from mocap), run as many gradient steps as steps were collected (times the UTD ratio),
checkpoint, and repeat until ``total_steps``. Ctrl-C or SIGTERM ends the current episode through SafeStop
and stops after its checkpoint; ``--resume`` continues where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from minitaur_hil.config import RobotConfig, config_hash
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system import run_lock
from minitaur_hil.system.config import TrainConfig, run_config_hash
from minitaur_hil.system.episode_loop import (
    MAX_EMPTY_IN_A_ROW,
    NextPolicy,
    TrainerError,
    collector_seed,
    exploration_rng,
    log_attachments,
    open_robot_seeded,
    run_collection,
)
from minitaur_hil.system.run_lock import RunLock
from minitaur_hil.system.rundir import RunDir, RunDirError
from minitaur_hil.system.schedules import LearnerSide, Schedule
from minitaur_hil.system.timing_split import TimeSplit

if TYPE_CHECKING:
    from collections.abc import Callable

    from minitaur_hil.control.records import StepRecord
    from minitaur_hil.control.reset_command import ResetCommand
    from minitaur_hil.system.collector import CollectedEpisode

__all__ = [
    "COLLECTOR_ID",
    "MAX_EMPTY_IN_A_ROW",
    "TrainSummary",
    "TrainerError",
    "collector_seed",
    "exploration_rng",
    "log_attachments",
    "open_robot_seeded",
    "train_in_process",
    "write_run_config",
]

COLLECTOR_ID = "local"
LEARNER_SPLIT = "learner (accept, and train or wait)"


@dataclass
class TrainSummary:
    run_dir: Path
    episodes: int
    env_steps: int
    updates: int
    wall_s: float
    last_speed_m_s: float
    stopped_by_operator: bool
    split: dict[str, float] = field(default_factory=dict)

    def text(self) -> str:
        status = "stopped by the operator" if self.stopped_by_operator else "done"
        return (
            f"{status}: {self.episodes} episodes, {self.env_steps} steps, {self.updates} updates in "
            f"{self.wall_s:.0f} s; last episode {self.last_speed_m_s:.3f} m/s; run in {self.run_dir}"
        )


def _stored_run_hash(path: Path) -> object:
    """The ``run_config_hash`` a run's config.toml records. A file that cannot be read is a TrainerError (exit
    2) naming it; it is left as it is."""
    import tomllib

    try:
        return tomllib.loads(path.read_text(encoding="utf-8")).get("run_config_hash")
    except OSError as exc:
        problem = f"cannot be read ({exc.strerror or exc})"
    except UnicodeDecodeError as exc:
        problem = f"is not UTF-8 text (byte {exc.start})"
    except tomllib.TOMLDecodeError as exc:
        problem = f"is not valid TOML ({exc})"
    raise TrainerError(
        f"{path} {problem}: it records which configuration this run belongs to, so the run cannot be resumed "
        "without it. Nothing was changed. Restore it from a backup (every episode log in episodes/ carries a copy "
        "as its config.toml attachment), or choose another --run-dir",
        exit_code=ExitCode.USAGE,
    )


def lock_run(run: RunDir, command: str, *, new_run: bool) -> RunLock:
    """:func:`run_lock.lock_run` with its refusal as a :class:`TrainerError` (exit 2)."""
    try:
        return run_lock.lock_run(run, command, new_run=new_run)
    except RunDirError as exc:
        raise TrainerError(str(exc), ExitCode.USAGE) from exc


def write_run_config(run: RunDir, robot: RobotConfig, train: TrainConfig, resume: bool) -> str:
    """Write config.toml (or, when resuming, check it is the same run); returns the run's config hash."""
    run_hash = run_config_hash(robot, train)
    doc = {
        "run_config_hash": run_hash,
        "link_config_hash": config_hash(robot),
        "robot": robot.model_dump(mode="json", exclude_none=True),
        "train": train.model_dump(mode="json", exclude_none=True),
    }
    claim_run_config(run, doc, resume)
    return run_hash


def claim_run_config(run: RunDir, doc: dict[str, Any], resume: bool) -> None:
    """Write a run's config.toml ``doc`` (with its ``run_config_hash``): a new run only where none is, a resume
    only of the run with the same hash (then rewritten, e.g. for a longer total_steps). Every kind of run,
    the robot's and a gymnasium task's, keeps its identity this way.

    :raises TrainerError: (exit 2) another run there, a run there without --resume, or nothing to resume.
    """
    import tomli_w

    run_hash = doc["run_config_hash"]
    if run.config.exists():
        found = _stored_run_hash(run.config)
        if found != run_hash:
            raise TrainerError(
                f"{run.config} belongs to a run with config hash {found}, this one has {run_hash}: "
                "use the same robot and training config to resume, or another --run-dir",
                exit_code=ExitCode.USAGE,
            )
        if not resume:
            raise TrainerError(
                f"{run.root} already holds a run: pass --resume or choose another --run-dir", ExitCode.USAGE
            )
    elif resume:
        raise TrainerError(f"nothing to resume in {run.root} (no config.toml)", ExitCode.USAGE)
    run.root.mkdir(parents=True, exist_ok=True)
    run.config.write_text(tomli_w.dumps(doc))


class _LearnerSink:
    """`train`'s weights source and episode sink: the learner of this run, behind its schedule."""

    def __init__(
        self, side: LearnerSide, train: TrainConfig, link_hash: str, progress: Any, split: TimeSplit,
        max_episodes: int | None,
    ) -> None:  # fmt: skip
        self.side, self.train, self.link_hash = side, train, link_hash
        self.progress, self.split, self.max_episodes = progress, split, max_episodes
        self.stored = 0
        self.rows: list[dict[str, Any]] = []

    def _show(self, ready: list[dict[str, Any]]) -> None:
        self.rows += ready
        self.progress.rows(ready, self.side.counters)

    def next_index(self) -> int:
        # Every stored episode has taken a position, one the replay had to leave out (a damaged file) too:
        # counting only the ingested ones would hand out a stored episode's seq again.
        return self.side.counters["inbox_applied"]

    def wants_more(self) -> bool:
        return self.side.counters["env_steps"] < self.train.total_steps and (
            self.max_episodes is None or self.stored < self.max_episodes
        )

    def next_policy(self, index: int) -> NextPolicy:
        if self.side.counters["env_steps"] < self.side.learning_starts:
            return NextPolicy(None)
        (version, arrays), ready = self.side.weights_for_next(self.link_hash)
        self._show(ready)
        return NextPolicy(arrays, version)

    def store(self, collected: CollectedEpisode) -> None:
        assert collected.episode is not None
        with self.split.measure(LEARNER_SPLIT):
            ready = self.side.submit(
                COLLECTOR_ID, collected.result.index, collected.episode.to_envelope(self.link_hash),
                collected.wall_s,
            )  # fmt: skip
        self.stored += 1
        self._show(ready)


def train_in_process(
    robot: RobotConfig,
    train: TrainConfig,
    run_root: Path,
    *,
    resume: bool = False,
    auto_reset: bool = True,
    console: Any | None = None,
    max_episodes: int | None = None,
    schedule: Schedule = "sync",
    reset_command: ResetCommand | None = None,
    live: Callable[[StepRecord], None] | None = None,
) -> TrainSummary:
    """Train until ``train.total_steps`` control steps were collected (or ``max_episodes`` more episodes).

    ``schedule`` (system.schedules): ``"sync"`` collects and trains one after the other (the paper's);
    ``"overlap"`` trains in a process of its own on each episode while the next is collected.
    """
    from minitaur_hil.control.operator_flow import RunStopError, check_auto_reset, preflight_table
    from minitaur_hil.logs.recorder_api import open_recorder
    from minitaur_hil.system.learner_process import LearnerProcessError
    from minitaur_hil.system.progress import TrainProgress
    from minitaur_hil.system.schedules import open_learner_side

    try:
        check_auto_reset(auto_reset, robot.is_emulated)
    except RunStopError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    run = RunDir(run_root)
    if resume and not run.config.exists():
        raise TrainerError(f"nothing to resume in {run.root} (no config.toml)", ExitCode.USAGE)
    with lock_run(run, "train", new_run=not resume):
        run_hash = write_run_config(run, robot, train, resume)  # first: it refuses a run that is not this one
        run.create()
        link_hash = config_hash(robot)
        try:
            side = open_learner_side(schedule, run, robot, train, resume, link_hash)
        except LearnerProcessError as exc:
            raise TrainerError(str(exc), exc.exit_code) from exc
        try:
            attachments = log_attachments(robot, run.config.read_bytes())
            if "calibration.toml" in attachments and not run.calibration.exists():
                run.calibration.write_bytes(attachments["calibration.toml"])
            # On the robot the encoding and disk writes get a process of their own, off the control loop's GIL.
            recorder = open_recorder(
                run.episodes,
                attachments,
                {"config_hash": run_hash, "robot": robot.name},
                writer="thread" if robot.is_emulated else "process",
            )
            operator = OperatorStop()
            split = TimeSplit()
            started = time.monotonic()
            progress = TrainProgress(console, train.total_steps, side.counters["env_steps"])
            learner = _LearnerSink(side, train, link_hash, progress, split, max_episodes)
            try:
                with progress:
                    outcome = run_collection(
                        robot, collector_id=COLLECTOR_ID, seed=train.seed, emulator_seed=train.seed,
                        recorder=recorder, operator=operator, source=learner, sink=learner, auto_reset=auto_reset,
                        ask=progress.ask, say=progress.say, announce=False, split=split, reset_command=reset_command, live=live,
                        show_preflight=None if console is None else lambda report: console.print(preflight_table(report)),
                    )  # fmt: skip
                with split.measure(LEARNER_SPLIT):
                    learner._show(side.end(side.counters["env_steps"] >= train.total_steps, link_hash))
            finally:
                recorder.close()
        except LearnerProcessError as exc:
            raise TrainerError(str(exc), exc.exit_code) from exc
        finally:
            side.close()
    last = side.counters
    rows = [row for row in learner.rows if "speed_m_s" in row]
    speed = float(rows[-1]["speed_m_s"]) if learner.stored and rows else 0.0
    totals = split.totals()
    totals["collection waited for the learner"] = side.waited_s
    return TrainSummary(
        run.root, last["episodes"], last["env_steps"], last["updates"], time.monotonic() - started, speed,
        outcome.stopped or operator.requested, totals,
    )  # fmt: skip
