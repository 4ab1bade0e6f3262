"""`minitaur-hil learn`: the learner as its own process, serving collectors and mocap jobs over ZeroMQ.

The loop alternates short link polls with bounded chunks of gradient steps, so handshakes and acks are
answered within tens of milliseconds even while the learner owes thousands of updates. When it has caught
up with the data it publishes new weights and writes a checkpoint; weights are also re-published every few
seconds for collectors that subscribed late (PUB/SUB drops messages sent before a subscription).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.keys import CurveKeys
from minitaur_hil.system.learner import Learner
from minitaur_hil.system.pose_store import PoseStores
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.zmq_link import LearnerEndpoints, LearnerServer

log = logging.getLogger(__name__)

UPDATE_CHUNK = 50
REPUBLISH_S = 3.0
# While data arrive faster than the updates they owe, new weights and a checkpoint still go out this often.
PUBLISH_EVERY_S = 30.0


@dataclass
class LearnerJobStatus:
    episodes: int
    env_steps: int
    updates: int
    policy_version: int
    owed: int
    link: dict[str, Any]


def fill_mocap_from_stream(envelope: dict[str, Any], poses: PoseStores, margin_s: float = 0.2) -> None:
    """Give an episode recorded without mocap the streamed poses of its robot's body over its time span."""
    if len(envelope.get("mocap_t", ())) or not len(envelope.get("t", ())):
        return
    t = np.asarray(envelope["t"], dtype=np.float64)
    store = poses.store(str(envelope.get("mocap_body", "")))
    track = store.track(float(t[0]) - margin_s, float(t[-1]) + margin_s)
    envelope["mocap_t"], envelope["mocap_pos"], envelope["mocap_tracked"] = track.t, track.pos, track.tracked


def serve_learner(
    run: RunDir,
    robot: RobotConfig,
    train: TrainConfig,
    cfg_hash: str,
    endpoints: LearnerEndpoints,
    keys: CurveKeys | None = None,
    resume: bool = False,
    stop: threading.Event | None = None,
    on_status: Callable[[LearnerJobStatus], None] | None = None,
) -> Learner:
    """Serve until ``stop`` is set (or forever). Returns the learner (closed) for inspection."""
    from minitaur_hil.system.trainer import write_run_config

    stop = stop or threading.Event()
    run.create()
    write_run_config(run, robot, train, resume)  # the same run identity rules as `train`
    learner = Learner(run, robot, train, resume=resume)
    poses = PoseStores(run.root / "mocap")

    def on_episode(collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        fill_mocap_from_stream(envelope, poses)
        stored = learner.accept(collector_id, seq, envelope)
        learner.finish_episode_rows()
        return stored

    server = LearnerServer(endpoints, cfg_hash, on_episode, on_pose=poses.add, keys=keys)
    published_at = -1e9
    last_weights: dict[str, Any] | None = None
    # Collectors act uniformly at random until they get weights; the first weights go out once the learner
    # has trained (past learning_starts), or at once when resuming a run that already has.
    dirty = learner.counters["updates"] > 0
    try:
        while not stop.is_set():
            server.poll(0.01)
            if learner.update(max_updates=UPDATE_CHUNK):
                dirty = True
            now = time.monotonic()
            if dirty and (learner.updates_owed() == 0 or now - published_at > PUBLISH_EVERY_S):
                learner.checkpoint({})
                last_weights = learner.weights_envelope(cfg_hash)
                server.publish_weights(last_weights)
                learner.snapshot_policy_if_due(cfg_hash)
                published_at, dirty = now, False
            elif last_weights is not None and now - published_at > REPUBLISH_S:
                server.publish_weights(last_weights)
                published_at = now
            if on_status is not None:
                on_status(
                    LearnerJobStatus(
                        learner.counters["episodes"],
                        learner.counters["env_steps"],
                        learner.counters["updates"],
                        learner.counters["policy_version"],
                        learner.updates_owed(),
                        vars(server.stats),
                    )
                )
    finally:
        if dirty:
            learner.checkpoint({})  # a clean stop (SIGTERM, Ctrl-C) keeps every update made
        server.close()
        poses.close()
        learner.close()
    return learner
