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
from minitaur_hil.system.zmq_link import COLLECTOR_KEYS_FILE, LearnerEndpoints, LearnerServer

log = logging.getLogger(__name__)

UPDATE_CHUNK = 50
REPUBLISH_S = 3.0
# While data arrive faster than the updates they owe, new weights and a checkpoint still go out this often.
PUBLISH_EVERY_S = 30.0
# After a failed write (a full disk), updates and checkpoints wait this long before they try again.
STORAGE_RETRY_S = 5.0
STORAGE_REMIND_S = 60.0


@dataclass
class LearnerJobStatus:
    episodes: int
    env_steps: int
    updates: int
    policy_version: int
    owed: int
    link: dict[str, Any]
    storage_ok: bool = True
    storage_failures: int = 0


def fill_mocap_from_stream(
    envelope: dict[str, Any], poses: PoseStores, margin_s: float = 0.2, max_samples: int | None = None
) -> None:
    """Give an episode recorded without mocap the streamed poses of its robot's body over its time span
    (at most ``max_samples`` of them, so a flood of streamed poses cannot make the episode too big)."""
    mocap_t, t = envelope.get("mocap_t"), envelope.get("t")
    if not isinstance(t, np.ndarray) or t.ndim != 1 or not len(t):
        return
    if not isinstance(mocap_t, np.ndarray) or len(mocap_t):
        return
    t = t.astype(np.float64)
    if not np.all(np.isfinite(t)):
        return
    body = envelope.get("mocap_body", "")
    track = poses.track(
        body if isinstance(body, str) else "",
        float(t.min()) - margin_s,
        float(t.max()) + margin_s,
        max_samples,
    )
    envelope["mocap_t"], envelope["mocap_pos"], envelope["mocap_tracked"] = track.t, track.pos, track.tracked


class StorageState:
    """Whether the learner can write to its disk, said once when that changes (and reminded now and then)."""

    def __init__(self) -> None:
        self.failures = 0
        self.failing_since: float | None = None
        self._reminded_at = 0.0

    @property
    def ok(self) -> bool:
        return self.failing_since is None

    def failed(self, what: str, exc: OSError) -> None:
        self.failures += 1
        now = time.monotonic()
        if self.failing_since is None:
            self.failing_since = self._reminded_at = now
            log.error(
                "cannot write %s: %s. The learner keeps running but acknowledges no episode until it can "
                "store again; collectors keep theirs spooled and re-send them. Free disk space.",
                what,
                exc,
            )
        elif now - self._reminded_at > STORAGE_REMIND_S:
            self._reminded_at = now
            log.error("still cannot write (%s: %s); %d failed writes so far", what, exc, self.failures)

    def recovered(self) -> None:
        if self.failing_since is not None:
            log.warning(
                "writing again after %.0f s (%d failed writes); acknowledging episodes again",
                time.monotonic() - self.failing_since,
                self.failures,
            )
            self.failing_since = None


class LearnerIntake:
    """What the link hands the learner. A malformed episode or pose raises :class:`WireError` (the link
    counts and drops it); one that cannot be stored (a full disk) is not acknowledged, and is said why."""

    def __init__(self, learner: Learner, poses: PoseStores, storage: StorageState | None = None) -> None:
        self.learner = learner
        self.poses = poses
        self.storage = storage or StorageState()

    def on_episode(self, collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        self.learner.parse(envelope)  # checked before the streamed poses are looked up, too
        fill_mocap_from_stream(envelope, self.poses, max_samples=self.learner.limits.max_mocap_samples)
        try:
            stored = self.learner.accept(collector_id, seq, envelope)
        except OSError as exc:
            self.storage.failed(f"episode {seq} of {collector_id!r} to {self.learner.run.replay}", exc)
            return False
        self.storage.recovered()
        try:
            self.learner.finish_episode_rows()
        except OSError as exc:  # the episode is stored (and acknowledged); its metrics row waits
            self.storage.failed(f"metrics rows to {self.learner.run.metrics}", exc)
        return stored

    def on_pose(self, pose: dict[str, Any]) -> None:
        try:
            self.poses.add(pose)
        except OSError as exc:
            self.storage.failed(f"poses to {self.poses.directory}", exc)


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
    from minitaur_hil.system.trainer import lock_run, write_run_config

    stop = stop or threading.Event()
    with lock_run(run, "learn", new_run=not resume):
        write_run_config(run, robot, train, resume)  # the same run identity rules as `train`
        run.create()
        return _serve(run, robot, train, cfg_hash, endpoints, keys, resume, stop, on_status)


def _serve(
    run: RunDir,
    robot: RobotConfig,
    train: TrainConfig,
    cfg_hash: str,
    endpoints: LearnerEndpoints,
    keys: CurveKeys | None,
    resume: bool,
    stop: threading.Event,
    on_status: Callable[[LearnerJobStatus], None] | None,
) -> Learner:
    learner = Learner(run, robot, train, resume=resume)
    poses = PoseStores(run.root / "mocap")
    intake = LearnerIntake(learner, poses)
    storage = intake.storage
    try:
        server = LearnerServer(
            endpoints,
            cfg_hash,
            intake.on_episode,
            on_pose=intake.on_pose,
            keys=keys,
            max_message_bytes=learner.limits.max_message_bytes,
            bindings_file=run.root / COLLECTOR_KEYS_FILE if keys is not None else None,
        )
    except BaseException:  # a port in use, a damaged collector_keys.json: the learner's files are closed
        poses.close()
        learner.close()
        raise
    published_at = -1e9
    retry_at = -1e9  # after a failed write, updates and checkpoints pause until then
    last_weights: dict[str, Any] | None = None
    # Collectors act uniformly at random until they get weights; the first weights go out once the learner
    # has trained (past learning_starts), or at once when resuming a run that already has.
    dirty = learner.counters["updates"] > 0
    try:
        while not stop.is_set():
            server.poll(0.01)
            now = time.monotonic()
            if now >= retry_at:
                try:
                    if learner.update(max_updates=UPDATE_CHUNK):
                        dirty = True
                    if dirty and (learner.updates_owed() == 0 or now - published_at > PUBLISH_EVERY_S):
                        learner.checkpoint({})
                        last_weights = learner.weights_envelope(cfg_hash)
                        server.publish_weights(last_weights)
                        learner.snapshot_policy_if_due(cfg_hash)
                        published_at, dirty = now, False
                        storage.recovered()
                except OSError as exc:
                    dirty = True
                    retry_at = now + STORAGE_RETRY_S
                    storage.failed(f"updates, checkpoint or policy under {run.root}", exc)
            if last_weights is not None and now - published_at > REPUBLISH_S:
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
                        dict(vars(server.stats)),  # a snapshot, as the counters are
                        storage.ok,
                        storage.failures,
                    )
                )
    finally:
        try:
            if dirty:
                learner.checkpoint({})  # a clean stop (SIGTERM, Ctrl-C) keeps every update made
        except OSError as exc:
            log.error("the final checkpoint failed (%s): --resume continues from the one before", exc)
        finally:
            server.close()
            poses.close()
            learner.close()
    return learner
