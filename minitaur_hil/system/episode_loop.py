"""The one collection loop of `train` and `collect`: open the robot, pre-flight, then episode after episode.

Per episode: ask the weights source what the next episode runs (uniform random until there are weights),
reset, run it through the :class:`~minitaur_hil.system.collector.Collector` (control loop, SafeStop, MCAP log),
hand it to the episode sink, and apply the operator flow (:mod:`minitaur_hil.control.operator_flow`). What
differs between the two commands is only where weights come from and where episodes go:

* `train`: the learner of this run (:mod:`system.schedules`), in this process or its own;
* `collect`: a remote learner over the link, with a durable spool in between (:mod:`system.collector_job`).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.safety.operator import OperatorStop

if TYPE_CHECKING:
    from minitaur_hil.control.preflight import PreflightReport
    from minitaur_hil.control.records import StepRecord
    from minitaur_hil.control.reset_command import ResetCommand
    from minitaur_hil.system.collector import CollectedEpisode
    from minitaur_hil.system.timing_split import TimeSplit

__all__ = [
    "MAX_EMPTY_IN_A_ROW",
    "EpisodeSink",
    "LoopOutcome",
    "NextPolicy",
    "TrainerError",
    "WeightsSource",
    "collector_seed",
    "exploration_rng",
    "log_attachments",
    "open_robot_seeded",
    "run_collection",
]

# With auto-reset, this many episodes in a row without a single step (each tripped during the stand-up) end the
# run instead of retrying forever.
MAX_EMPTY_IN_A_ROW = 3


class TrainerError(RuntimeError):
    """A run of `train` or `collect` cannot go on; ``exit_code`` as the CLI documents (1 failure, 2
    configuration, 3 safety or operator)."""

    def __init__(self, message: str, exit_code: int = ExitCode.FAILURE) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True)
class NextPolicy:
    """What the next episode runs: ``arrays`` None = uniform random actions (no trained weights yet)."""

    arrays: dict[str, np.ndarray] | None
    version: int = 0
    age_s: float = 0.0


class WeightsSource(Protocol):
    def next_policy(self, index: int) -> NextPolicy:
        """Called before episode ``index``; may wait (e.g. for the learner's first training)."""
        ...


class EpisodeSink(Protocol):
    def next_index(self) -> int:
        """The index of the next episode (counted from 0; a resumed run goes on from its own count)."""
        ...

    def wants_more(self) -> bool:
        """Whether another episode is wanted (steps left, episode limit, a stop request)."""
        ...

    def store(self, collected: CollectedEpisode) -> None:
        """Take a collected episode with at least one step; durable (or on its way) when this returns."""
        ...


@dataclass
class LoopOutcome:
    stored: int
    stopped: bool  # by the operator, while more episodes were wanted


def exploration_rng(seed: int, episode_index: int, collector_id: str = "local") -> np.random.Generator:
    """One generator per (collector, episode), derived from the seed: a resumed run explores as an
    uninterrupted one, and two robots on the same seed never share a noise sequence."""
    return np.random.default_rng([seed, episode_index, zlib.crc32(collector_id.encode())])


def collector_seed(seed: int, collector_id: str) -> int:
    """The emulator seed of one collector: the run's seed mixed with the collector's id."""
    return (seed + zlib.crc32(collector_id.encode())) % 2**31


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


def open_robot_seeded(robot: RobotConfig, seed: int) -> Any:
    """Open the robot (the emulator seeded by ``seed``); a failure to open is a TrainerError."""
    from minitaur_hil.control.opened_robot import open_robot

    if robot.is_emulated:
        robot = robot.model_copy(update={"emulator": robot.emulator.model_copy(update={"seed": seed})})
    try:
        return open_robot(robot)
    except (OSError, ValueError, RuntimeError) as exc:
        raise TrainerError(f"cannot open the robot {robot.name!r}: {exc}") from exc


def run_collection(
    robot: RobotConfig,
    *,
    collector_id: str,
    seed: int,
    emulator_seed: int,
    recorder: Any | None,
    operator: OperatorStop,
    source: WeightsSource,
    sink: EpisodeSink,
    auto_reset: bool,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
    show_preflight: Callable[[PreflightReport], None] | None = None,
    announce: bool = True,
    split: TimeSplit | None = None,
    reset_command: ResetCommand | None = None,
    live: Callable[[StepRecord], None] | None = None,
) -> LoopOutcome:
    """Collect episodes until the sink wants no more or the operator stops; the robot is parked by SafeStop
    after every episode and closed on every exit path.

    :raises TrainerError: the robot cannot be opened, a pre-flight failed (exit code 1), SafeStop did not
        confirm (3), ``auto_reset`` on hardware (2), or :data:`MAX_EMPTY_IN_A_ROW` episodes in a row ended before
        their first step with auto-reset.
    """
    from contextlib import nullcontext

    from minitaur_hil.control.operator_flow import OperatorFlow, RunStopError, check_auto_reset
    from minitaur_hil.robot.observation import ACT_DIM
    from minitaur_hil.system.collector import Collector
    from minitaur_hil.system.policies import GaussianNumpyPolicy, UniformRandomPolicy

    def timed(name: str) -> Any:
        return split.measure(name) if split is not None else nullcontext()

    try:
        check_auto_reset(auto_reset, robot.is_emulated)
    except RunStopError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    stored = 0
    empty_in_a_row = 0
    try:
        with operator.signals(), open_robot_seeded(robot, emulator_seed) as session:
            flow = OperatorFlow(
                session, operator, auto_reset, ask, say, show_preflight, announce, reset_command=reset_command
            )
            collector = Collector(session, robot, collector_id, recorder, operator=operator, live=live)
            try:
                flow.before_first()
                while sink.wants_more():
                    index = sink.next_index()
                    choice = source.next_policy(index)
                    rng = exploration_rng(seed, index, collector_id)
                    policy: Any = (
                        UniformRandomPolicy(ACT_DIM, rng)
                        if choice.arrays is None
                        else GaussianNumpyPolicy(choice.arrays, rng, choice.version)
                    )
                    with timed("reset"):
                        flow.reset_before_episode()
                    collected = collector.run_episode(
                        policy, episode_index=index, seq=index, policy_version=policy.version,
                        policy_age_s=choice.age_s,
                    )  # fmt: skip
                    if split is not None:
                        split.add_collect(collected.result, collected.wall_s)
                    if collected.episode is None:  # a stop or a trip before the first step: nothing to learn
                        say(collected.no_steps_line())
                        empty_in_a_row += 1
                        if not flow.after_episode(collected.result, index, True, index=index):
                            return LoopOutcome(stored, stopped=True)
                        if auto_reset and empty_in_a_row >= MAX_EMPTY_IN_A_ROW:
                            raise TrainerError(
                                f"{empty_in_a_row} episodes in a row ended before their first step; the last: "
                                f"{collected.no_steps_line()}"
                            )
                        continue
                    empty_in_a_row = 0
                    sink.store(collected)
                    stored += 1
                    more = sink.wants_more()
                    if not flow.after_episode(collected.result, sink.next_index(), more, index=index):
                        return LoopOutcome(stored, stopped=more)
            finally:
                collector.close()
    except RunStopError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    return LoopOutcome(stored, stopped=False)
