"""`minitaur-hil collect`: the data-collection job on the robot's computer, linked to a remote learner.

It never waits on the link: each episode is spooled to disk (fsynced) before it is offered to the learner,
and stays there until acknowledged, so a learner that is away, restarting or slow costs nothing but disk.
New weights are picked up between episodes only; each episode records the policy version it ran and that
policy's age. A collector killed with kill -9 resumes its sequence numbers from its state file and spool, and
re-sends whatever was not acknowledged.
"""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tomli_w

from minitaur_hil.config import RobotConfig, config_hash
from minitaur_hil.durable import write_atomic
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system.episode_loop import (
    NextPolicy,
    TrainerError,
    collector_seed,
    log_attachments,
    run_collection,
)
from minitaur_hil.system.keys import CurveKeys
from minitaur_hil.system.run_lock import lock_run
from minitaur_hil.system.rundir import RunDir, RunDirError
from minitaur_hil.system.spool import CollectorIdError, Spool, check_collector_id
from minitaur_hil.system.zmq_clients import CollectorClient
from minitaur_hil.system.zmq_link import LearnerEndpoints

if TYPE_CHECKING:
    from collections.abc import Callable

    from minitaur_hil.control.records import StepRecord
    from minitaur_hil.control.reset_command import ResetCommand
    from minitaur_hil.system.collector import CollectedEpisode


def default_collector_id(hostname: str) -> str:
    """A valid collector id from a host name (the id a host name already is, when it is one)."""
    candidate = re.sub(r"[^A-Za-z0-9_.-]", "-", hostname)[:64]
    candidate = re.sub(r"_{2,}", "_", candidate).lstrip("_.-").rstrip("_")
    try:
        return check_collector_id(candidate)
    except CollectorIdError:
        return "robot"


def _state_path(run: RunDir, collector_id: str) -> Path:
    return run.root / f"collector-{collector_id}.json"


def load_next_seq(run: RunDir, collector_id: str, spool: Spool) -> int:
    path = _state_path(run, collector_id)
    floor = 0
    if path.exists():
        try:
            floor = int(json.loads(path.read_text())["next_seq"])
        except (ValueError, KeyError, TypeError) as exc:
            raise TrainerError(
                f"{path} is damaged ({exc}); move it away to start the sequence from the spool"
            ) from exc
    return spool.next_seq(floor)


class _LinkSink:
    """`collect`'s weights source and episode sink: the newest weights the learner sent, and the spool."""

    def __init__(
        self, client: CollectorClient, spool: Spool, run: RunDir, collector_id: str, cfg_hash: str, seq: int,
        max_episodes: int | None, stop: threading.Event, console: Any | None,
    ) -> None:  # fmt: skip
        self.client, self.spool, self.run, self.collector_id = client, spool, run, collector_id
        self.cfg_hash, self.seq, self.max_episodes, self.stop = cfg_hash, seq, max_episodes, stop
        self.console = console
        self.weights: dict[str, Any] | None = None
        self.stored = 0

    def next_index(self) -> int:
        return self.seq

    def wants_more(self) -> bool:
        return not self.stop.is_set() and (self.max_episodes is None or self.stored < self.max_episodes)

    def next_policy(self, index: int) -> NextPolicy:
        self.client.service()
        latest = self.client.poll_weights()
        if latest is not None:
            self.weights = latest
        if self.weights is None:
            return NextPolicy(None)
        age = max(0.0, time.time() - float(self.weights["created_t"]))
        return NextPolicy(self.weights["policy"], int(self.weights["policy_version"]), age)

    def store(self, collected: CollectedEpisode) -> None:
        episode = collected.episode
        assert episode is not None
        self.client.send_episode(self.seq, episode.to_envelope(self.cfg_hash))
        self.seq += 1
        write_atomic(_state_path(self.run, self.collector_id), json.dumps({"next_seq": self.seq}).encode())
        self.stored += 1
        if self.console is not None:
            self.console.print(
                f"episode {self.seq - 1}: {episode.steps} steps, {episode.end_reason}, policy v{episode.policy_version} "
                f"(age {episode.policy_age_s:.1f} s), spooled {len(self.spool)}"
            )


def run_collector(
    robot: RobotConfig,
    run_root: Path,
    collector_id: str,
    endpoints: LearnerEndpoints,
    *,
    keys: CurveKeys | None = None,
    max_episodes: int | None = None,
    seed: int = 0,
    auto_reset: bool = True,
    stop: threading.Event | None = None,
    console: Any | None = None,
    flush_timeout_s: float = 5.0,
    handshake_wait_s: float = 2.0,
    reset_command: ResetCommand | None = None,
    live: Callable[[StepRecord], None] | None = None,
) -> int:
    """Collect until stopped (or ``max_episodes``); returns the number of episodes collected."""
    from minitaur_hil.control.operator_flow import RunStopError, check_auto_reset
    from minitaur_hil.logs.recorder_api import open_recorder

    try:
        check_collector_id(collector_id)
        check_auto_reset(auto_reset, robot.is_emulated)
    except CollectorIdError as exc:
        raise TrainerError(f"--id: {exc}", ExitCode.USAGE) from exc
    except RunStopError as exc:
        raise TrainerError(str(exc), exc.exit_code) from exc
    run = RunDir(run_root)
    try:
        lock = lock_run(run, "collect", new_run=False)
    except RunDirError as exc:
        raise TrainerError(str(exc), ExitCode.USAGE) from exc
    with lock:
        cfg_hash = config_hash(robot)
        spool = Spool(run.spool(collector_id))
        seq = load_next_seq(run, collector_id, spool)
        client = CollectorClient(endpoints, collector_id, cfg_hash, spool, keys=keys)
        recorder = open_recorder(
            run.episodes / collector_id,
            log_attachments(robot, tomli_w.dumps(robot.model_dump(mode="json", exclude_none=True)).encode()),
            {"config_hash": cfg_hash, "collector": collector_id},
            writer="thread" if robot.is_emulated else "process",
        )
        stop = stop or threading.Event()
        say = console.print if console is not None else print
        job = _LinkSink(client, spool, run, collector_id, cfg_hash, seq, max_episodes, stop, console)
        try:
            # A short wait for the handshake, so a collector with the wrong config fails before it moves the
            # robot; a learner that is simply away is not waited for.
            deadline = time.monotonic() + handshake_wait_s
            while not client.connected and time.monotonic() < deadline:
                client.service(timeout_s=0.05)
            try:
                run_collection(
                    robot, collector_id=collector_id, seed=seed, emulator_seed=collector_seed(seed, collector_id) + seq,
                    recorder=recorder, operator=OperatorStop(), source=job, sink=job, auto_reset=auto_reset, say=say,
                    announce=False, reset_command=reset_command, live=live,
                )  # fmt: skip
            finally:
                client.flush(flush_timeout_s)
        finally:
            client.close()
            recorder.close()
    return job.stored
