"""Replay buffer: a preallocated numpy ring with episode boundaries, in memory only.

Transition ``g`` (counted over the run) always lives in slot ``g % capacity``, so a buffer refilled in arrival
order has the same layout as the one that was filled the first time, and a resumed run samples the same
transitions for the same random numbers. Durability is the caller's: the robot's training keeps every episode
in the run's durable replay (``system.spool.Inbox``) and refills this buffer from it on resume; the gymnasium
trainer keeps the contents in its checkpoint (:meth:`ReplayBuffer.contents`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")


class Batch(NamedTuple):
    """A sampled minibatch (numpy, float32 except the boolean flags as float32 0/1)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


@dataclass(frozen=True)
class Episode:
    """One episode's transitions: arrays of length T (terminated/truncated are per-step booleans)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    def __len__(self) -> int:
        return int(self.rewards.shape[0])


def make_episode(
    obs: Any, actions: Any, rewards: Any, next_obs: Any, terminated: Any, truncated: Any
) -> Episode:
    """Validate and normalise an episode. A scalar flag marks the last transition only."""
    o = np.ascontiguousarray(obs, dtype=np.float32)
    a = np.ascontiguousarray(actions, dtype=np.float32)
    r = np.ascontiguousarray(rewards, dtype=np.float32).reshape(-1)
    no = np.ascontiguousarray(next_obs, dtype=np.float32)
    t = r.shape[0]
    if t == 0:
        raise ValueError("an episode needs at least one transition")
    if o.ndim != 2 or o.shape[0] != t or no.shape != o.shape or a.ndim != 2 or a.shape[0] != t:
        raise ValueError(
            f"shape mismatch: obs {o.shape}, actions {a.shape}, rewards {r.shape}, next_obs {no.shape}"
        )

    def flags(x: Any, name: str) -> np.ndarray:
        f = np.asarray(x, dtype=bool)
        if f.ndim == 0:
            out = np.zeros(t, dtype=bool)
            out[-1] = bool(f)
            return out
        if f.shape != (t,):
            raise ValueError(f"{name} must be a scalar or shape ({t},), got {f.shape}")
        return np.ascontiguousarray(f)

    term, trunc = flags(terminated, "terminated"), flags(truncated, "truncated")
    for name, arr in (("obs", o), ("actions", a), ("rewards", r), ("next_obs", no)):
        if not np.isfinite(arr).all():
            raise ValueError(f"non-finite values in {name}")
    return Episode(o, a, r, no, term, trunc)


class ReplayBuffer:
    """Fixed-capacity transition store with uniform sampling.

    :param capacity: transitions kept in memory (oldest evicted first).
    :param obs_dim: observation size.
    :param act_dim: action size.
    :param seed: seed of the sampling generator.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        seed: int | None = None,
    ) -> None:
        if capacity <= 0:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.truncated = np.zeros(capacity, dtype=np.float32)
        self.episode_id = np.full(capacity, -1, dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self.transitions_added = 0
        self.episodes_added = 0
        self._pending = 0  # transitions of the episode in progress

    # -- memory ------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return min(self.transitions_added, self.capacity)

    @property
    def position(self) -> int:
        """Slot the next transition goes to."""
        return self.transitions_added % self.capacity

    @property
    def nbytes(self) -> int:
        """Bytes held by the preallocated arrays."""
        arrays = (self.obs, self.next_obs, self.actions, self.rewards, self.terminated, self.truncated)
        return sum(x.nbytes for x in arrays) + self.episode_id.nbytes

    @staticmethod
    def bytes_for(capacity: int, obs_dim: int, act_dim: int) -> int:
        """Memory of a buffer of this size, without allocating it."""
        return capacity * (4 * (2 * obs_dim + act_dim) + 4 * 3 + 8)

    def _place(self, start: int, ep: Episode, episode_id: int) -> None:
        """Write transitions with global indices start .. start+T-1 into their slots."""
        t = len(ep)
        skip = max(0, t - self.capacity)  # an episode longer than the buffer keeps its tail
        g = start + skip
        n = t - skip
        done = 0
        while done < n:
            slot = (g + done) % self.capacity
            k = min(n - done, self.capacity - slot)
            src = slice(skip + done, skip + done + k)
            dst = slice(slot, slot + k)
            self.obs[dst] = ep.obs[src]
            self.next_obs[dst] = ep.next_obs[src]
            self.actions[dst] = ep.actions[src]
            self.rewards[dst] = ep.rewards[src]
            self.terminated[dst] = ep.terminated[src]
            self.truncated[dst] = ep.truncated[src]
            self.episode_id[dst] = episode_id
            done += k

    def add_episode(
        self, obs: Any, actions: Any, rewards: Any, next_obs: Any, terminated: Any, truncated: Any
    ) -> int:
        """Append one episode (arrays of length T).

        ``terminated`` (no bootstrap: a fall) and ``truncated`` (time limit or safety stop with a real next
        observation: bootstrap) are kept apart. Returns the episode's id.
        """
        ep = make_episode(obs, actions, rewards, next_obs, terminated, truncated)
        if ep.obs.shape[1] != self.obs_dim or ep.actions.shape[1] != self.act_dim:
            raise ValueError(
                f"expected obs dim {self.obs_dim} and action dim {self.act_dim}, "
                f"got {ep.obs.shape[1]} and {ep.actions.shape[1]}"
            )
        return self._append(ep)

    def add(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Add one transition of the episode in progress; it can be sampled at once.

        The episode is closed by the transition with ``terminated`` or ``truncated``, or by :meth:`end_episode`.
        """
        o = np.asarray(obs, dtype=np.float32).reshape(self.obs_dim)
        a = np.asarray(action, dtype=np.float32).reshape(self.act_dim)
        no = np.asarray(next_obs, dtype=np.float32).reshape(self.obs_dim)
        r = np.float32(reward)
        if not (np.isfinite(o).all() and np.isfinite(a).all() and np.isfinite(no).all() and np.isfinite(r)):
            raise ValueError("non-finite values in transition")
        slot = self.transitions_added % self.capacity
        self.obs[slot], self.actions[slot], self.next_obs[slot], self.rewards[slot] = o, a, no, r
        self.terminated[slot], self.truncated[slot] = float(terminated), float(truncated)
        self.episode_id[slot] = self.episodes_added
        self._pending += 1
        self.transitions_added += 1
        if terminated or truncated:
            self.end_episode()

    @property
    def pending(self) -> int:
        """Transitions of the episode in progress (added with :meth:`add`, not yet closed)."""
        return self._pending

    def end_episode(self) -> int | None:
        """Close the episode in progress (e.g. after a safety stop); returns its id, None if there was none."""
        if not self._pending:
            return None
        self._pending = 0
        self.episodes_added += 1
        return self.episodes_added - 1

    def _append(self, ep: Episode) -> int:
        if self._pending:
            raise RuntimeError("an episode is in progress (add() without end_episode())")
        episode_id = self.episodes_added
        start = self.transitions_added
        self._place(start, ep, episode_id)
        self.transitions_added += len(ep)
        self.episodes_added += 1
        return episode_id

    def sample(self, batch_size: int) -> Batch:
        """Uniform minibatch with replacement."""
        n = len(self)
        if n == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self.rng.integers(0, n, size=batch_size)
        return Batch(
            np.take(self.obs, idx, axis=0),
            np.take(self.actions, idx, axis=0),
            np.take(self.rewards, idx),
            np.take(self.next_obs, idx, axis=0),
            np.take(self.terminated, idx),
            np.take(self.truncated, idx),
        )

    def episode_slices(self) -> list[tuple[int, int, int]]:
        """(episode id, first slot, length) of each episode with transitions in memory, oldest first.

        An episode that wraps around the end of the ring appears once with its first slot; a partly evicted
        oldest episode reports only its remaining length.
        """
        n = len(self)
        if n == 0:
            return []
        start = (self.transitions_added - n) % self.capacity
        order = (start + np.arange(n)) % self.capacity
        ids = self.episode_id[order]
        cuts = np.flatnonzero(np.diff(ids)) + 1
        firsts = np.concatenate(([0], cuts))
        lengths = np.diff(np.concatenate((firsts, [n])))
        return [(int(ids[f]), int(order[f]), int(m)) for f, m in zip(firsts, lengths, strict=True)]

    # -- checkpoint state --------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Counters and the sampling generator's state (not the contents: see :meth:`contents`)."""
        return {
            "capacity": self.capacity,
            "transitions_added": self.transitions_added,
            "episodes_added": self.episodes_added,
            "position": self.position,
            "rng": json.dumps(self.rng.bit_generator.state),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the sampling generator; the contents must already be here (refilled, or :meth:`restore`).

        :raises ValueError: when the buffer holds fewer transitions than when the checkpoint was written.
        """
        if int(state["transitions_added"]) > self.transitions_added:
            raise ValueError(
                f"checkpoint saw {state['transitions_added']} transitions, this buffer has "
                f"{self.transitions_added}: refill it from the stored episodes first"
            )
        self.rng.bit_generator.state = json.loads(str(state["rng"]))

    def contents(self) -> dict[str, np.ndarray]:
        """The filled slots and the counters, for a checkpoint that carries the replay (:meth:`restore`).

        :raises RuntimeError: while an episode is in progress (a checkpoint belongs between episodes).
        """
        if self._pending:
            raise RuntimeError("an episode is in progress: end it before taking the replay's contents")
        n = min(self.transitions_added, self.capacity)
        arrays = {name: getattr(self, name)[:n].copy() for name in (*_FIELDS, "episode_id")}
        arrays["counters"] = np.array([self.transitions_added, self.episodes_added], dtype=np.int64)
        return arrays

    def restore(self, contents: Mapping[str, np.ndarray]) -> None:
        """Inverse of :meth:`contents` on a buffer of the same capacity and dimensions.

        :raises ValueError: for contents of another shape.
        """
        n = len(contents["rewards"])
        if n > self.capacity or contents["obs"].shape[1:] != (self.obs_dim,):
            raise ValueError(f"replay contents of {n} x {contents['obs'].shape[1:]} do not fit this buffer")
        for name in (*_FIELDS, "episode_id"):
            getattr(self, name)[:n] = contents[name]
        self.transitions_added, self.episodes_added = (int(v) for v in contents["counters"])
        self._pending = 0
