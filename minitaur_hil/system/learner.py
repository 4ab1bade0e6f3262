"""The learner job: episodes in, rewards from mocap, durable replay, SAC updates, weights out, checkpoints.

The learner is the same object in one process (the trainer hands it episodes directly) and behind ZeroMQ
(`minitaur-hil learn`). Every accepted episode is first written, fsynced, to the run's durable replay
(``replay/``, one msgpack envelope per episode, deduplicated by (collector, seq)); the in-memory
:class:`~minitaur_hil.rl.replay.ReplayBuffer` is derived from it, on start and after any crash, in arrival
order, so a resumed run samples from exactly the buffer it had. Rewards are computed here, from mocap poses
joined to the step times, so a change of reward weights never needs new robot data.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.robot.mdp import JointBand, episode_rewards
from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM, MOTOR_COLUMNS, OBS_DIM, ROLL_COLUMN
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.episode import Episode, EpisodeLimits
from minitaur_hil.system.join import interpolate_poses
from minitaur_hil.system.metrics import CsvLog
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.spool import Inbox
from minitaur_hil.system.tensorboard_log import TensorBoardLog, open_tensorboard
from minitaur_hil.system.wire import PROTOCOL_VERSION, WireError

log = logging.getLogger(__name__)


@dataclass
class Transitions:
    """An episode turned into replay transitions, with the count of steps that had no fresh pose."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    stale_steps: int
    forward_m: float  # mocap progress over the fresh part of the episode
    reward_sum: float  # unscaled


def episode_to_transitions(ep: Episode, robot: RobotConfig, train: TrainConfig) -> Transitions:
    """Rewards from the joined poses; transitions touching a step without a fresh tracked pose are left out."""
    joined = interpolate_poses(ep.t, ep.mocap, train.mocap_max_gap_s)
    n = ep.steps
    x = np.where(joined.fresh, joined.pos[:, 0], 0.0)
    obs_next = ep.observation[1:].astype(np.float64)
    rewards = episode_rewards(
        robot.reward,
        x,
        ep.action.astype(np.float64),
        obs_next[:, ROLL_COLUMN],
        obs_next[:, MOTOR_COLUMNS],
        policy_dt_s=1.0 / robot.rates.policy_hz,
        joint_band=JointBand.for_robot(robot),
    )
    valid = joined.fresh[:-1] & joined.fresh[1:]
    terminated = np.zeros(n, dtype=bool)
    truncated = np.zeros(n, dtype=bool)
    if n:
        terminated[-1] = ep.terminated
        truncated[-1] = ep.truncated
    fresh_x = joined.pos[joined.fresh, 0]
    forward = float(fresh_x[-1] - fresh_x[0]) if len(fresh_x) >= 2 else 0.0
    return Transitions(
        obs=ep.policy_input[:-1][valid],
        actions=ep.action[valid],
        rewards=(rewards[valid] * train.reward_scale).astype(np.float32),
        next_obs=ep.policy_input[1:][valid],
        terminated=terminated[valid],
        truncated=truncated[valid],
        stale_steps=int(n - valid.sum()),
        forward_m=forward,
        reward_sum=float(rewards[valid].sum()),
    )


EPISODE_COLUMNS = (
    "episode", "collector", "seq", "steps", "total_steps", "return", "forward_m", "speed_m_s", "stale_steps",
    "end_reason", "terminated", "terminal_dropped", "policy_version", "policy_age_s", "updates", "alpha", "entropy",
    "critic_loss", "actor_loss", "alpha_loss", "q1", "wall_s", "collect_s", "update_s",
)  # fmt: skip
UPDATE_COLUMNS = (
    "update", "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "target_entropy", "q1", "q2",
    "q_pi", "target_q", "update_time_s",
)  # fmt: skip


def check_dims(ep: Episode) -> Episode:
    """The learner's shapes: 12-d observations, the policy's input, 8 actions (hosts on other versions)."""
    if (
        ep.observation.shape[1] != OBS_DIM
        or ep.policy_input.shape[1] != INPUT_DIM
        or ep.action.shape[1] != ACT_DIM
    ):
        raise WireError(
            f"episode of shapes observation {ep.observation.shape}, policy input {ep.policy_input.shape}, "
            f"action {ep.action.shape}; this learner takes {OBS_DIM}, {INPUT_DIM} and {ACT_DIM} columns"
        )
    return ep


def check_transitions(tr: Transitions) -> Transitions:
    """The replay's own checks on an episode's transitions (finite values, shapes), as a :class:`WireError`,
    so an episode the replay would reject is never stored."""
    from minitaur_hil.rl.replay import make_episode

    if len(tr.actions):
        try:
            make_episode(tr.obs, tr.actions, tr.rewards, tr.next_obs, tr.terminated, tr.truncated)
        except ValueError as exc:
            raise WireError(f"episode unusable for the replay: {exc}") from exc
    if not (math.isfinite(tr.forward_m) and math.isfinite(tr.reward_sum)):
        raise WireError("episode gives non-finite progress or return")
    return tr


def _episodes_written(path: Path) -> int:
    """The episode index after the last one a run's metrics.csv has a row for. Rows carry the episode's index
    from 0 (its position among the stored episodes); files written before that counted from 1, with seq 0 in
    their first row, and their last value is already the count."""
    if not path.exists():
        return 0
    from minitaur_hil.system.metrics import read_csv

    rows = read_csv(path)
    try:
        first, last = int(rows[0]["episode"]), int(rows[-1]["episode"])
        seq = rows[0].get("seq")
        legacy = first == 1 and (seq is None or int(seq) == 0)
    except (IndexError, KeyError, ValueError):
        return 0
    return last if legacy else last + 1


def _last_int(path: Path, column: str) -> int:
    """The last row's ``column`` of a metrics CSV (0 when there is none)."""
    if not path.exists():
        return 0
    from minitaur_hil.system.metrics import read_csv

    rows = read_csv(path)
    try:
        return int(rows[-1][column]) if rows else 0
    except (KeyError, ValueError):
        return 0


class Learner:
    """SAC on the episodes of one or more collectors.

    :param run: the run directory (inbox, replay, checkpoints, metrics live there).
    :param robot: the robot config (reward weights, episode length); its hash is the link's config hash.
    :param train: the training settings.
    :param resume: continue from ``run``'s latest checkpoint (and its replay) instead of starting fresh.
    :param catch_up: add the stored episodes the checkpoint has not seen to the replay now. The overlapped
        schedule passes False: it first reruns the training owed at the checkpoint, then ingests them
        (:meth:`ingest_stored`), the order the uninterrupted run had.
    """

    def __init__(
        self, run: RunDir, robot: RobotConfig, train: TrainConfig, resume: bool = False, catch_up: bool = True
    ) -> None:
        from minitaur_hil.rl.cpu_tuning import available_cores, learner_threads
        from minitaur_hil.rl.replay import ReplayBuffer
        from minitaur_hil.rl.sac import SACAgent

        self.run = run
        self.robot = robot
        self.train = train
        self.limits = EpisodeLimits.for_robot(robot)
        self.sac_cfg = train.sac_config()
        # Unset, the learner has every core (the sync schedule alternates it with collection; the overlapped
        # one sets torch_threads to leave the collector a core: learner_process.py).
        split = learner_threads(train.torch_threads or available_cores())
        self.agent = SACAgent(
            INPUT_DIM, ACT_DIM, self.sac_cfg, device=train.device, seed=train.seed, split_update=split,
            precision=train.precision,
        )  # fmt: skip
        self.inbox = Inbox(run.replay)
        self.replay = ReplayBuffer(self.sac_cfg.replay_capacity, INPUT_DIM, ACT_DIM, seed=train.seed + 1)
        self.counters: dict[str, int] = {
            "episodes": 0, "env_steps": 0, "updates": 0, "policy_version": 0, "inbox_applied": 0,
            "exported_at_updates": -1, "snapshot_multiple": 0,
        }  # fmt: skip
        self._exported: dict[str, np.ndarray] | None = None
        self.last_update: dict[str, float] = {}
        self._pending_rows: list[dict[str, Any]] = []
        # Stored episodes not yet in the replay, as parsed when stored (by inbox position): never read back.
        self._held: dict[int, tuple[Episode, Transitions]] = {}
        self.unusable_episodes = 0
        # After a crash, episodes past the last checkpoint are ingested again: their rows are already written.
        # Opened first: opening drops a last line a crash cut short, which the counts below must not read.
        self.episodes_log = CsvLog(run.metrics, EPISODE_COLUMNS)
        self.updates_log = CsvLog(run.updates, UPDATE_COLUMNS)
        self._rows_done = _episodes_written(run.metrics)
        self._updates_done = _last_int(run.updates, "update")
        self.tensorboard: TensorBoardLog | None = None
        self.resume_extra: dict[str, Any] = {}
        if resume:
            self._resume()
        elif len(self.inbox):
            raise FileExistsError(
                f"{run.root} already holds a run; pass --resume or choose another --run-dir"
            )
        # Only once the run is known good: a refused resume (a damaged checkpoint) must change nothing.
        self.tensorboard = open_tensorboard(run.root, train.tensorboard)
        if catch_up:
            self.ingest_stored()

    # -- data ----------------------------------------------------------------------------------------------
    def parse(self, envelope: dict[str, Any]) -> tuple[Episode, Transitions]:
        """The episode an envelope holds and its transitions, checked completely: shapes, bounds (this robot's
        episode length, actions in [-1, 1], finite values) and everything the replay checks.

        :raises WireError: for anything that is not such an episode (and for nothing else).
        """
        if not isinstance(envelope, dict) or envelope.get("v") != PROTOCOL_VERSION:
            got = envelope.get("v") if isinstance(envelope, dict) else type(envelope).__name__
            raise WireError(f"episode of protocol {got!r}, expected {PROTOCOL_VERSION}")
        episode = check_dims(Episode.from_envelope(envelope, self.limits))
        return episode, check_transitions(episode_to_transitions(episode, self.robot, self.train))

    def accept(self, collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        """Store an episode durably and add it (and any stored before it) to the replay.

        Returns True once stored, also for a duplicate (False only from :meth:`store`).

        :raises WireError: for an envelope that is not a well-formed episode of ``collector_id``'s ``seq``.
        :raises OSError: when it cannot be stored (a full disk): nothing is stored, it may be offered again.
        """
        self.store(collector_id, seq, envelope)
        self.ingest_stored()
        return True

    def store(self, collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        """Store an episode durably (fsynced) without adding it to the replay yet; False for a duplicate.

        The episode is checked completely before anything is stored, so what is stored can always be trained
        on. The overlapped schedule stores each episode as soon as it is collected, while the learner is still
        training on the one before, and adds it to the replay (:meth:`ingest_stored`) once that training ends.

        :raises WireError: for an envelope that is not a well-formed episode of ``collector_id``'s ``seq``.
        :raises OSError: when it cannot be stored (a full disk): nothing is stored, it may be offered again.
        """
        episode, transitions = self.parse(envelope)
        if (episode.collector_id, episode.seq) != (collector_id, seq):
            raise WireError(
                f"episode of collector {episode.collector_id!r} seq {episode.seq} offered as "
                f"{collector_id!r} seq {seq}"
            )
        if not self.inbox.accept(collector_id, seq, envelope):
            return False
        self._held[len(self.inbox) - 1] = (episode, transitions)
        return True

    @property
    def stored_not_ingested(self) -> int:
        """Episodes stored durably that the replay has not taken yet."""
        return len(self.inbox) - self.counters["inbox_applied"]

    def _stored_episode(self, position: int) -> tuple[Episode, Transitions] | None:
        """The stored episode at ``position``, or None (logged, counted) when it cannot be used: one bad
        file must not keep the learner from starting, nor stop it from training on the ones after."""
        try:
            return self.parse(self.inbox.read(position))
        except WireError as exc:
            self.unusable_episodes += 1
            log.warning(
                "stored episode %d of %s is unusable and left out: %s", position, self.run.replay, exc
            )
            return None

    def ingest_stored(self) -> None:
        """Add every stored episode the replay has not taken, in arrival order: as parsed when stored, or read
        back from the disk after a restart (an unusable file is left out, logged and counted)."""
        while self.counters["inbox_applied"] < len(self.inbox):
            position = self.counters["inbox_applied"]
            stored = self._held.pop(position, None) or self._stored_episode(position)
            if stored is not None:
                self._ingest(*stored, position)
            self.counters["inbox_applied"] += 1

    def replay_from_inbox(self, count: int) -> None:
        """Rebuild the in-memory replay from the first ``count`` stored episodes (used on resume)."""
        for position in range(count):
            stored = self._stored_episode(position)
            if stored is None:
                continue
            _, tr = stored
            if len(tr.actions):
                self.replay.add_episode(
                    tr.obs, tr.actions, tr.rewards, tr.next_obs, tr.terminated, tr.truncated
                )

    def _ingest(self, ep: Episode, tr: Transitions, position: int) -> None:
        if len(tr.actions):
            self.replay.add_episode(tr.obs, tr.actions, tr.rewards, tr.next_obs, tr.terminated, tr.truncated)
        self.counters["episodes"] += 1
        self.counters["env_steps"] += ep.steps
        if tr.stale_steps:
            log.warning("episode %d of %s: %d steps without a fresh tracked pose got no reward",
                        ep.index, ep.collector_id, tr.stale_steps)  # fmt: skip
        self._pending_rows.append(
            {
                # The episode's index in the run, from 0: its position in the durable store, which a damaged
                # file before it (left out of the replay) does not shift.
                "episode": position,
                "collector": ep.collector_id,
                "seq": ep.seq,
                "steps": ep.steps,
                "total_steps": self.counters["env_steps"],
                "return": tr.reward_sum,
                "forward_m": tr.forward_m,
                "speed_m_s": tr.forward_m / max(ep.t[-1] - ep.t[0], 1e-9) if ep.steps else 0.0,
                "stale_steps": tr.stale_steps,
                "end_reason": ep.end_reason,
                "terminated": int(ep.terminated),
                # A fall whose last step had no fresh pose loses its transition, and with it the terminal flag.
                "terminal_dropped": int(ep.terminated and not bool(tr.terminated.any())),
                "policy_version": ep.policy_version,
                "policy_age_s": ep.policy_age_s,
                "collect_s": ep.stats.get("wall_s", 0.0),
            }
        )

    # -- learning ------------------------------------------------------------------------------------------
    def updates_owed(self) -> int:
        """Gradient steps owed by the schedule: UTD x collected steps, once past learning_starts."""
        if (
            self.counters["env_steps"] < self.sac_cfg.learning_starts
            or len(self.replay) < self.sac_cfg.batch_size
        ):
            return 0
        owed = int(self.sac_cfg.utd_ratio) * (self.counters["env_steps"] - int(self.sac_cfg.learning_starts))
        return max(0, owed - self.counters["updates"])

    def update(self, max_updates: int | None = None, between: Callable[[], None] | None = None) -> int:
        """Run the owed gradient steps (at most ``max_updates``); returns how many ran.

        ``between`` is called after each step (the overlapped learner stores newly collected episodes there);
        it must not change the replay.
        """
        n = self.updates_owed()
        if max_updates is not None:
            n = min(n, max_updates)
        for _ in range(n):
            metrics = self.agent.update(self.replay.sample(self.sac_cfg.batch_size))
            self.counters["updates"] += 1
            self.last_update = metrics
            if self.counters["updates"] > self._updates_done:
                self.updates_log.write({"update": self.counters["updates"], **metrics})
                if self.tensorboard is not None:
                    self.tensorboard.update(self.counters["updates"], metrics)
            if between is not None:
                between()
        return n

    def finish_episode_rows(self, wall_s: float = 0.0, update_s: float = 0.0) -> list[dict[str, Any]]:
        """Write the metrics rows of the episodes ingested since the last call, with the learner's state."""
        rows, self._pending_rows = self._pending_rows, []
        for done, row in enumerate(rows):
            try:
                self._finish_row(row, wall_s, update_s)
            except OSError:
                self._pending_rows = rows[done:] + self._pending_rows  # a full disk: written next time
                raise
        return rows

    def _finish_row(self, row: dict[str, Any], wall_s: float, update_s: float) -> None:
        self._fill_row(row, wall_s, update_s)
        if int(row["episode"]) >= self._rows_done:
            self.episodes_log.write(row)
            self._rows_done = int(row["episode"]) + 1
            if self.tensorboard is not None:
                self.tensorboard.episode(row)

    def _fill_row(self, row: dict[str, Any], wall_s: float, update_s: float) -> None:
        u = self.last_update
        row.update(
            updates=self.counters["updates"], alpha=self.agent.alpha, entropy=u.get("entropy", float("nan")),
            critic_loss=u.get("critic_loss", float("nan")), actor_loss=u.get("actor_loss", float("nan")),
            alpha_loss=u.get("alpha_loss", float("nan")), q1=u.get("q1", float("nan")), wall_s=wall_s,
            update_s=update_s,
        )  # fmt: skip

    # -- weights and checkpoints -----------------------------------------------------------------------------
    def export_weights(self, cfg_hash: str) -> tuple[int, dict[str, np.ndarray]]:
        """The current policy as (version, its arrays), also written to ``policy/latest.npz``.

        The version goes up only when the agent was updated since the last export, so the same weights always
        carry the same version, also across a resume.
        """
        from minitaur_hil.rl.export import export_policy, policy_arrays
        from minitaur_hil.robot.observation import HISTORY_LENGTH, OBS_NAMES

        if self._exported is not None and self.counters["exported_at_updates"] == self.counters["updates"]:
            return self.counters["policy_version"], self._exported
        version = self.counters["policy_version"]
        if self.counters["exported_at_updates"] != self.counters["updates"]:
            version += 1
        obs_spec = {"dim": INPUT_DIM, "names": list(OBS_NAMES), "history": HISTORY_LENGTH}
        action_spec = {"dim": ACT_DIM, "low": [-1.0] * ACT_DIM, "high": [1.0] * ACT_DIM}
        # The counters move only once the file is written: a failed write (a full disk) must not leave a new
        # version number on the old arrays.
        export_policy(self.agent, self.run.policy_latest, obs_spec, action_spec, cfg_hash)
        self._exported = policy_arrays(self.agent, obs_spec, action_spec, cfg_hash)
        self.counters["policy_version"] = version
        self.counters["exported_at_updates"] = self.counters["updates"]
        return version, self._exported

    def snapshot_policy_if_due(self, cfg_hash: str) -> Path | None:
        """Keep the current policy as ``policy/steps_NNNNNNN.npz`` when the collected steps passed another
        multiple of ``train.policy_snapshot_steps`` since the last snapshot (once trained at all)."""
        every = self.train.policy_snapshot_steps
        if not every or not self.counters["updates"]:
            return None
        multiple = self.counters["env_steps"] // every
        if multiple <= self.counters["snapshot_multiple"]:
            return None
        from minitaur_hil.durable import copy_atomic

        self.export_weights(cfg_hash)
        target = self.run.policy_snapshot(self.counters["env_steps"])
        copy_atomic(self.run.policy_latest, target)
        self.counters["snapshot_multiple"] = multiple
        return target

    def weights_envelope(self, cfg_hash: str) -> dict[str, Any]:
        """Weights for the link: the policy's named arrays travel as msgpack raw array bytes."""
        version, arrays = self.export_weights(cfg_hash)
        return {
            "v": PROTOCOL_VERSION, "kind": "weights", "cfg_hash": cfg_hash, "policy_version": version,
            "created_t": time.time(), "policy": arrays,
        }  # fmt: skip

    def checkpoint(self, extra: dict[str, Any] | None = None) -> Path:
        """Checkpoint the agent, replay and counters, and the metrics rows still owed: a resume that reruns the
        training of an ingested episode writes its row then (the episode is not ingested again)."""
        from minitaur_hil.system.checkpointing import save_run_checkpoint

        extra = {**(extra or {}), "pending_rows": self._pending_rows}
        return save_run_checkpoint(
            self.run, self.agent, self.replay, self.counters, self.train.checkpoint_keep_every, extra
        )

    def _resume(self) -> None:
        from minitaur_hil.system.checkpointing import load_run_checkpoint

        if not self.run.checkpoint_latest.exists():
            # Killed before its first checkpoint: every stored episode is replayed into a fresh agent.
            log.warning(
                "%s has no checkpoint yet; resuming from its %d stored episodes",
                self.run.root,
                len(self.inbox),
            )
            return

        def rebuild(count: int) -> int:
            before = self.unusable_episodes
            self.replay_from_inbox(count)
            return self.unusable_episodes - before

        counters, self.resume_extra = load_run_checkpoint(
            self.run, self.agent, self.replay, len(self.inbox), rebuild
        )
        self._pending_rows = list(self.resume_extra.pop("pending_rows", []))
        if "snapshot_multiple" not in counters:  # a checkpoint from before the counter was kept
            every = self.train.policy_snapshot_steps
            counters["snapshot_multiple"] = counters.get("env_steps", 0) // every if every else 0
        self.counters.update(counters)

    def close(self) -> None:
        self.agent.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        for csv_log in (self.episodes_log, self.updates_log):
            try:
                csv_log.close()
            except OSError as exc:  # a full disk: the rows not yet written are lost, the episodes are not
                log.error("closing %s failed: %s", csv_log.path, exc)
