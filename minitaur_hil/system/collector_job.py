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
from typing import Any

import tomli_w

from minitaur_hil.config import RobotConfig, config_hash
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system.keys import CurveKeys
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.spool import CollectorIdError, Spool, check_collector_id, write_atomic
from minitaur_hil.system.trainer import (
    MAX_EMPTY_IN_A_ROW,
    TrainerError,
    collector_seed,
    exploration_rng,
    log_attachments,
    open_robot_seeded,
)
from minitaur_hil.system.zmq_clients import CollectorClient
from minitaur_hil.system.zmq_link import LearnerEndpoints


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
) -> int:
    """Collect until stopped (or ``max_episodes``); returns the number of episodes collected."""
    from minitaur_hil.logs.recorder_api import open_recorder
    from minitaur_hil.robot.observation import ACT_DIM
    from minitaur_hil.system.bench_flow import BenchFlow, RunStopError
    from minitaur_hil.system.collector import Collector
    from minitaur_hil.system.policies import GaussianNumpyPolicy, UniformRandomPolicy

    try:
        check_collector_id(collector_id)
    except CollectorIdError as exc:
        raise TrainerError(f"--id: {exc}", 2) from exc
    if auto_reset and not robot.is_emulated:
        raise TrainerError("--auto-reset is for the emulator only: on the robot a person resets it", 2)
    run = RunDir(run_root)
    run.root.mkdir(parents=True, exist_ok=True)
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
    operator = OperatorStop()
    stop = stop or threading.Event()
    weights: dict[str, Any] | None = None
    collected = 0
    empty_in_a_row = 0
    try:
        # A short wait for the handshake, so a collector with the wrong config fails before it moves the
        # robot; a learner that is simply away is not waited for.
        deadline = time.monotonic() + handshake_wait_s
        while not client.connected and time.monotonic() < deadline:
            client.service(timeout_s=0.05)
        with (
            operator.signals(),
            open_robot_seeded(robot, collector_seed(seed, collector_id) + seq) as session,
        ):
            say = console.print if console is not None else print
            flow = BenchFlow(session, operator, auto_reset, ask=input, say=say)
            collector = Collector(session, robot, collector_id, recorder, operator=operator)
            try:
                flow.before_first()
                while not stop.is_set():
                    if max_episodes is not None and collected >= max_episodes:
                        break
                    client.service()
                    latest = client.poll_weights()
                    if latest is not None:
                        weights = latest
                    rng = exploration_rng(seed, seq, collector_id)
                    policy: Any
                    if weights is None:
                        policy, age = UniformRandomPolicy(ACT_DIM, rng), 0.0
                    else:
                        policy = GaussianNumpyPolicy(weights["policy"], rng, int(weights["policy_version"]))
                        age = max(0.0, time.time() - float(weights["created_t"]))
                    flow.reset_before_episode()
                    done = collector.run_episode(
                        policy, episode_index=seq, seq=seq, policy_version=policy.version, policy_age_s=age
                    )
                    if done.episode is None:  # a stop or a trip before the first step: nothing to send
                        say(done.no_steps_line())
                        empty_in_a_row += 1
                        more = max_episodes is None or collected < max_episodes
                        if not flow.after_episode(done.result, seq, more):
                            break
                        if auto_reset and empty_in_a_row >= MAX_EMPTY_IN_A_ROW:
                            raise TrainerError(
                                f"{empty_in_a_row} episodes in a row ended before their first step; the last: "
                                f"{done.no_steps_line()}"
                            )
                        continue
                    empty_in_a_row = 0
                    client.send_episode(seq, done.episode.to_envelope(cfg_hash))
                    seq += 1
                    write_atomic(_state_path(run, collector_id), json.dumps({"next_seq": seq}).encode())
                    collected += 1
                    more = max_episodes is None or collected < max_episodes
                    if not flow.after_episode(done.result, seq, more):
                        break
                    if console is not None:
                        console.print(
                            f"episode {seq - 1}: {done.episode.steps} steps, {done.episode.end_reason}, "
                            f"policy v{policy.version} (age {age:.1f} s), spooled {len(spool)}"
                        )
            finally:
                collector.close()
        client.flush(flush_timeout_s)
    except RunStopError as exc:
        client.flush(flush_timeout_s)
        raise TrainerError(str(exc), exc.exit_code) from exc
    finally:
        client.close()
        recorder.close()
    return collected
