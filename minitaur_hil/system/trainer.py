"""`minitaur-hil train` in one process: the paper's Algorithm 1 on the robot or the built-in emulator.

Per iteration: collect one episode with the current stochastic policy (uniform random until
``learning_starts``), park the robot safely (the loop's SafeStop), hand the episode to the learner (durable
replay, rewards from mocap), run as many gradient steps as steps were collected (times the UTD ratio),
checkpoint, and repeat until ``total_steps``. Ctrl-C or SIGTERM ends the current episode through SafeStop
and stops after its checkpoint; ``--resume`` continues where it stopped.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from minitaur_hil.config import RobotConfig, config_hash
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system.config import TrainConfig, run_config_hash
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.schedules import Schedule
from minitaur_hil.system.timing_split import TimeSplit

COLLECTOR_ID = "local"
# With auto-reset, this many episodes in a row without a single step (each tripped during the stand-up) end the
# run instead of retrying forever.
MAX_EMPTY_IN_A_ROW = 3


class TrainerError(RuntimeError):
    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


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


def exploration_rng(seed: int, episode_index: int, collector_id: str = COLLECTOR_ID) -> np.random.Generator:
    """One generator per (collector, episode), derived from the seed: a resumed run explores as an
    uninterrupted one, and two robots on the same seed never share a noise sequence."""
    return np.random.default_rng([seed, episode_index, zlib.crc32(collector_id.encode())])


def collector_seed(seed: int, collector_id: str) -> int:
    """The emulator seed of one collector: the run's seed mixed with the collector's id."""
    return (seed + zlib.crc32(collector_id.encode())) % 2**31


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
        exit_code=2,
    )


def write_run_config(run: RunDir, robot: RobotConfig, train: TrainConfig, resume: bool) -> str:
    """Write config.toml (or, when resuming, check it is the same run); returns the run's config hash."""
    import tomli_w

    run_hash = run_config_hash(robot, train)
    doc = {
        "run_config_hash": run_hash,
        "link_config_hash": config_hash(robot),
        "robot": robot.model_dump(mode="json", exclude_none=True),
        "train": train.model_dump(mode="json", exclude_none=True),
    }
    if run.config.exists():
        found = _stored_run_hash(run.config)
        if found != run_hash:
            raise TrainerError(
                f"{run.config} belongs to a run with config hash {found}, this one has {run_hash}: "
                "use the same robot and training config to resume, or another --run-dir",
                exit_code=2,
            )
        if not resume:
            raise TrainerError(
                f"{run.root} already holds a run: pass --resume or choose another --run-dir", 2
            )
        run.config.write_text(tomli_w.dumps(doc))  # e.g. a longer total_steps
    else:
        if resume:
            raise TrainerError(f"nothing to resume in {run.root} (no config.toml)", 2)
        run.config.write_text(tomli_w.dumps(doc))
    return run_hash


def log_attachments(robot: RobotConfig, config_toml: bytes) -> dict[str, bytes]:
    """What every MCAP log carries: the effective config, the DBC files and the calibration in force."""
    from minitaur_hil.resources import data_dir

    files: dict[str, bytes] = {"config.toml": config_toml}
    for name in ("mit_motor.dbc", "imu.dbc"):
        entry = data_dir("drivers").joinpath(name)
        if entry.is_file():
            files[name] = entry.read_bytes()
    calibration = robot.calibration or Path(str(data_dir("calibration").joinpath("emulated.toml")))
    if Path(calibration).is_file():
        files["calibration.toml"] = Path(calibration).read_bytes()
    return files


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
) -> TrainSummary:
    """Train until ``train.total_steps`` control steps were collected (or ``max_episodes`` more episodes).

    ``schedule`` (system.schedules): ``"sync"`` collects and trains one after the other (the paper's);
    ``"overlap"`` trains in a process of its own on each episode while the next is collected.
    """
    from minitaur_hil.logs.recorder_api import open_recorder
    from minitaur_hil.robot.observation import ACT_DIM
    from minitaur_hil.system.bench_flow import BenchFlow, RunStopError, print_preflight
    from minitaur_hil.system.collector import Collector
    from minitaur_hil.system.learner_process import LearnerProcessError
    from minitaur_hil.system.policies import GaussianNumpyPolicy, UniformRandomPolicy
    from minitaur_hil.system.progress import TrainProgress
    from minitaur_hil.system.schedules import open_learner_side

    if auto_reset and not robot.is_emulated:
        raise TrainerError("--auto-reset is for the emulator only: on the robot a person resets it", 2)
    run = RunDir(run_root)
    if resume and not run.config.exists():
        raise TrainerError(f"nothing to resume in {run.root} (no config.toml)", 2)
    run.create()
    run_hash = write_run_config(run, robot, train, resume)
    link_hash = config_hash(robot)
    try:
        side = open_learner_side(schedule, run, robot, train, resume, link_hash)
    except LearnerProcessError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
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
    episodes_this_run = 0
    progress = TrainProgress(console, train.total_steps, side.counters["env_steps"])
    stopped = False
    empty_in_a_row = 0
    rows: list[dict[str, Any]] = []
    try:
        with operator.signals(), open_robot_seeded(robot, train.seed) as session, progress:
            flow = BenchFlow(session, operator, auto_reset, ask=progress.ask, say=progress.say,
                             show_preflight=print_preflight(console) if console is not None else None)  # fmt: skip
            collector = Collector(session, robot, COLLECTOR_ID, recorder, operator=operator)
            try:
                flow.before_first()
                while side.counters["env_steps"] < train.total_steps and not stopped:
                    if max_episodes is not None and episodes_this_run >= max_episodes:
                        break
                    index = side.counters["episodes"]
                    rng = exploration_rng(train.seed, index)
                    policy: Any
                    if side.counters["env_steps"] < side.learning_starts:
                        policy = UniformRandomPolicy(ACT_DIM, rng)
                    else:
                        (version, arrays), ready = side.weights_for_next(link_hash)
                        progress.rows(ready, side.counters)
                        policy = GaussianNumpyPolicy(arrays, rng, version)
                    with split.measure("reset"):
                        flow.reset_before_episode()
                    collected = collector.run_episode(
                        policy,
                        episode_index=index,
                        seq=index,
                        policy_version=policy.version,
                        policy_age_s=0.0,
                    )
                    split.add_collect(collected.result, collected.wall_s)
                    if collected.episode is None:  # a stop or a trip before the first step: nothing to learn
                        progress.say(collected.no_steps_line())
                        stopped = not flow.after_episode(collected.result, index, True)
                        empty_in_a_row += 1
                        if not stopped and flow.auto_reset and empty_in_a_row >= MAX_EMPTY_IN_A_ROW:
                            raise TrainerError(
                                f"{empty_in_a_row} episodes in a row ended before their first step; the last: "
                                f"{collected.no_steps_line()}"
                            )
                        continue
                    empty_in_a_row = 0
                    with split.measure("learner (accept, and train or wait)"):
                        ready = side.submit(
                            COLLECTOR_ID, index, collected.episode.to_envelope(link_hash), collected.wall_s
                        )
                    rows += ready
                    progress.rows(ready, side.counters)
                    episodes_this_run += 1
                    more = side.counters["env_steps"] < train.total_steps and (
                        max_episodes is None or episodes_this_run < max_episodes
                    )
                    stopped = (
                        not flow.after_episode(collected.result, side.counters["episodes"], more) and more
                    )
            finally:
                collector.close()
        with split.measure("learner (accept, and train or wait)"):
            ready = side.end(side.counters["env_steps"] >= train.total_steps, link_hash)
        rows += ready
        progress.rows(ready, side.counters)
    except RunStopError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    except LearnerProcessError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    finally:
        recorder.close()
        side.close()
    last = side.counters
    speed = float(rows[-1]["speed_m_s"]) if episodes_this_run and rows else 0.0
    totals = split.totals()
    totals["collection waited for the learner"] = side.waited_s
    return TrainSummary(
        run.root, last["episodes"], last["env_steps"], last["updates"], time.monotonic() - started, speed,
        stopped or operator.requested, totals,
    )  # fmt: skip


def open_robot_seeded(robot: RobotConfig, seed: int) -> Any:
    """Open the robot (the emulator seeded by the run's seed); a failure to open is a TrainerError."""
    from minitaur_hil.control.session import open_robot

    if robot.is_emulated:
        robot = robot.model_copy(update={"emulator": robot.emulator.model_copy(update={"seed": seed})})
    try:
        return open_robot(robot)
    except (OSError, ValueError, RuntimeError) as exc:
        raise TrainerError(f"cannot open the robot {robot.name!r}: {exc}") from exc
