"""Replay buffer: preallocated numpy ring, episode boundaries, durable per-episode append on disk.

On disk (``path``)::

    meta.json            obs_dim, act_dim, format version
    index.jsonl          one JSON line per stored episode: id, first global transition index, length, sha256
    episodes/NNNNNNNN.npz  the episode's arrays (np.savez of plain numeric arrays; loaded with allow_pickle=False)

An episode file is written to a temporary name, fsynced and renamed, then its index line is appended and
fsynced, so a kill -9 loses at most the episode being added. Transition ``g`` (counted over the run) always
lives in slot ``g % capacity``, so a buffer reopened from disk has the same layout as the one that wrote it and a
resumed run samples the same transitions for the same random numbers.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from minitaur_hil.rl._durable import atomic_open, fsync_dir

FORMAT_VERSION = 1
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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class ReplayBuffer:
    """Fixed-capacity transition store with uniform sampling.

    :param capacity: transitions kept in memory (oldest evicted first).
    :param obs_dim: observation size.
    :param act_dim: action size.
    :param path: directory of the durable copy; existing episodes there are loaded (the newest that fit).
    :param seed: seed of the sampling generator.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        path: str | Path | None = None,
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
        self._pending: list[tuple[np.ndarray, ...]] = []
        self.damaged: list[str] = []
        """Episode files found unreadable or with a wrong checksum when the buffer was opened."""
        self.path = Path(path) if path is not None else None
        if self.path is not None:
            self._open_dir(self.path)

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
        """Append one episode (arrays of length T); durable on disk before this returns when path is set.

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

        The episode is closed (written to disk when path is set) by the transition with ``terminated`` or
        ``truncated``, or by :meth:`end_episode`. Until then it lives only in memory: a crash loses it.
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
        self._pending.append(
            (o, a, np.asarray(r), no, np.asarray(bool(terminated)), np.asarray(bool(truncated)))
        )
        self.transitions_added += 1
        if terminated or truncated:
            self.end_episode()

    @property
    def pending(self) -> int:
        """Transitions of the episode in progress (added with :meth:`add`, not yet durable)."""
        return len(self._pending)

    def end_episode(self) -> int | None:
        """Close the episode in progress (e.g. after a safety stop); returns its id, None if there was none."""
        if not self._pending:
            return None
        cols = list(zip(*self._pending, strict=True))
        ep = make_episode(*(np.stack(c) for c in cols))
        start = self.transitions_added - len(ep)
        self._pending = []
        episode_id = self.episodes_added
        if self.path is not None:
            self._write_episode(self.path, episode_id, start, ep)
        self.episodes_added += 1
        return episode_id

    def _append(self, ep: Episode) -> int:
        if self._pending:
            raise RuntimeError("an episode is in progress (add() without end_episode())")
        episode_id = self.episodes_added
        start = self.transitions_added
        if self.path is not None:
            self._write_episode(self.path, episode_id, start, ep)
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

    def rebuild(self, episodes: Iterable[Episode | Mapping[str, Any] | tuple[Any, ...]]) -> int:
        """Replace the buffer (and its disk copy) with these episodes, e.g. re-derived from the episode logs.

        Items are :class:`Episode`, mappings with the six field names, or 6-tuples in field order.
        Returns the number of transitions added.
        """
        if self.path is not None:
            for f in (self.path / "episodes").glob("*.npz"):
                f.unlink()
            for f in (self.path / "episodes").glob(".tmp-*"):
                f.unlink()
            (self.path / "index.jsonl").unlink(missing_ok=True)
            fsync_dir(self.path)
        self.transitions_added = 0
        self.episodes_added = 0
        self._pending = []
        self.episode_id.fill(-1)
        self.damaged = []
        for item in episodes:
            if isinstance(item, Episode):
                fields = tuple(getattr(item, f) for f in _FIELDS)
            elif isinstance(item, Mapping):
                fields = tuple(item[f] for f in _FIELDS)
            else:
                fields = tuple(item)
            self.add_episode(*fields)
        return self.transitions_added

    # -- checkpoint state --------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Counters and the sampling generator's state (the contents live on disk or in the episode logs)."""
        return {
            "capacity": self.capacity,
            "transitions_added": self.transitions_added,
            "episodes_added": self.episodes_added,
            "position": self.position,
            "rng": json.dumps(self.rng.bit_generator.state),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the sampling generator; the contents must already be here (reopened from disk).

        :raises ValueError: when the buffer holds fewer transitions than when the checkpoint was written.
        """
        if int(state["transitions_added"]) > self.transitions_added:
            raise ValueError(
                f"checkpoint saw {state['transitions_added']} transitions, this buffer has "
                f"{self.transitions_added}: reopen it from its directory or rebuild it from the episode logs"
            )
        self.rng.bit_generator.state = json.loads(str(state["rng"]))

    # -- disk --------------------------------------------------------------------------------------------------
    def _open_dir(self, root: Path) -> None:
        (root / "episodes").mkdir(parents=True, exist_ok=True)
        meta_path = root / "meta.json"
        meta = {"format": FORMAT_VERSION, "obs_dim": self.obs_dim, "act_dim": self.act_dim}
        if meta_path.exists():
            found = json.loads(meta_path.read_text())
            if found != meta:
                raise ValueError(f"replay at {root} has {found}, expected {meta}")
        else:
            with atomic_open(meta_path) as fh:
                fh.write(json.dumps(meta).encode())
        records = self._read_index(root)
        # Adopt files whose index line was lost (killed between rename and index append).
        known = {r["file"] for r in records}
        next_start = records[-1]["start"] + records[-1]["length"] if records else 0
        next_id = records[-1]["id"] + 1 if records else 0
        for stale in (root / "episodes").glob(".tmp-*"):
            stale.unlink()  # an episode that was being written when the process died
        for f in sorted((root / "episodes").glob("[0-9]*.npz")):
            if f.name in known or int(f.stem) < next_id:
                continue
            try:
                ep = self._load_file(f)
            except (OSError, ValueError, KeyError):
                self.damaged.append(f.name)
                continue
            rec = {
                "id": int(f.stem),
                "file": f.name,
                "start": next_start,
                "length": len(ep),
                "sha256": _sha256(f),
            }
            self._append_index(root, rec)
            records.append(rec)
            next_start += len(ep)
            next_id = int(f.stem) + 1
        total = next_start
        keep_from = total - self.capacity
        for rec in records:
            if rec["start"] + rec["length"] <= keep_from:
                continue
            f = root / "episodes" / rec["file"]
            try:
                if _sha256(f) != rec["sha256"]:
                    raise ValueError("checksum mismatch")
                ep = self._load_file(f)
            except (OSError, ValueError, KeyError):
                self.damaged.append(rec["file"])
                continue
            self._place(int(rec["start"]), ep, int(rec["id"]))
        self.transitions_added = total
        self.episodes_added = next_id

    @staticmethod
    def _read_index(root: Path) -> list[dict[str, Any]]:
        index = root / "index.jsonl"
        if not index.exists():
            return []
        records = []
        lines = index.read_text().splitlines()
        for line in lines:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a torn last line from a crash mid-append
        if len(records) != len(lines):
            # Rewrite without the torn tail so later appends start on a clean line; the episode whose line
            # was torn is adopted again from its file.
            with atomic_open(index) as fh:
                fh.write("".join(json.dumps(r, sort_keys=True) + "\n" for r in records).encode())
        return records

    @staticmethod
    def _append_index(root: Path, rec: dict[str, Any]) -> None:
        with (root / "index.jsonl").open("a") as f:
            f.write(json.dumps(rec, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def _load_file(self, f: Path) -> Episode:
        with np.load(f, allow_pickle=False) as z:
            ep = make_episode(*(z[name] for name in _FIELDS))
        if ep.obs.shape[1] != self.obs_dim or ep.actions.shape[1] != self.act_dim:
            raise ValueError(f"{f.name}: wrong dimensions")
        return ep

    def _write_episode(self, root: Path, episode_id: int, start: int, ep: Episode) -> None:
        name = f"{episode_id:08d}.npz"
        final = root / "episodes" / name
        with atomic_open(final) as f:
            np.savez(f, **{name_: getattr(ep, name_) for name_ in _FIELDS})
        rec = {"id": episode_id, "file": name, "start": start, "length": len(ep), "sha256": _sha256(final)}
        self._append_index(root, rec)
