"""The learner's record of the poses a mocap job streamed, for episodes whose collector had no mocap of its own.

One store per rigid body (``PoseStores``), so several robots under one mocap system never share a track; at
most :data:`MAX_BODIES` of them, so a stream of made-up body names cannot open a file each.
Poses arrive only while the learner runs: an episode spooled while it was away needs the collector's own
mocap. Every pose is appended to ``mocap_poses.bin`` (fixed 40-byte little-endian records: t, x, y, z, tracked) so a
learner restart keeps them; :meth:`track` returns the samples in a time window as a :class:`MocapTrack`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from minitaur_hil.system.episode import MAX_TEXT, MocapTrack
from minitaur_hil.system.wire import WireError

_RECORD = np.dtype([("t", "<f8"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("tracked", "<f8")])
MAX_BODIES = 16


@dataclass(frozen=True)
class Pose:
    """One streamed pose, checked: a finite time on the common clock, a position (NaN when not tracked)."""

    body_key: str
    t: float
    pos: tuple[float, float, float]
    tracked: bool

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> Pose:
        """The pose a message holds; raises :class:`WireError` for anything malformed, never another error."""
        body = msg.get("body_key", "")
        if not isinstance(body, str) or len(body) > MAX_TEXT:
            raise WireError(f"pose body_key must be a string of at most {MAX_TEXT} characters")
        t = msg.get("t")
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
            raise WireError(f"pose without a finite time t (got {type(t).__name__})")
        raw = msg.get("pos", (math.nan, math.nan, math.nan))
        if isinstance(raw, (list, tuple)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw
        ):
            raw = np.asarray(raw, dtype=np.float64)
        if not isinstance(raw, np.ndarray) or raw.shape != (3,) or raw.dtype.kind not in "fiu":
            raise WireError("pose pos must be 3 numbers")
        tracked = msg.get("tracked", False)
        if not isinstance(tracked, bool):
            raise WireError("pose tracked must be true or false")
        x, y, z = (float(v) for v in raw.astype(np.float64))
        return cls(body, float(t), (x, y, z), tracked)


class PoseStore:
    def __init__(self, path: Path) -> None:
        self.path = path
        self._chunks: list[np.ndarray] = []
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            raw = path.read_bytes()
            usable = len(raw) - len(raw) % _RECORD.itemsize
            if usable != len(raw):
                os.truncate(
                    path, usable
                )  # a torn last record from a crash: cut it, or every later one shifts
            if usable:
                self._chunks.append(np.frombuffer(raw[:usable], dtype=_RECORD).copy())
        # Unbuffered: a failed write (a full disk) must not stay in a buffer to land later, shifted.
        self._fh = path.open("ab", buffering=0)
        self._size = self._fh.seek(0, os.SEEK_END)
        self._merged: np.ndarray | None = None

    def add(self, pose: dict[str, Any] | Pose) -> None:
        """Append a pose. :raises WireError: for a malformed one; :raises OSError: when it cannot be written
        (then the file is as it was before)."""
        p = pose if isinstance(pose, Pose) else Pose.from_message(pose)
        rec = np.array([(p.t, *p.pos, float(p.tracked))], _RECORD)
        data = rec.tobytes()
        try:
            written = self._fh.write(data)
            if written != len(data):
                raise OSError(f"short write to {self.path} ({written} of {len(data)} bytes)")
        except OSError:
            os.ftruncate(self._fh.fileno(), self._size)  # no torn record in the middle of the file
            raise
        self._size += len(data)
        self._chunks.append(rec)
        self._merged = None

    def __len__(self) -> int:
        return sum(len(c) for c in self._chunks)

    def track(self, t0: float, t1: float, max_samples: int | None = None) -> MocapTrack:
        """The samples in [t0, t1]; evenly thinned to ``max_samples`` when there are more."""
        if self._merged is None:
            merged = np.concatenate(self._chunks) if self._chunks else np.zeros(0, _RECORD)
            self._merged = np.sort(merged, order="t")
            self._chunks = [self._merged]
        m = self._merged
        sel = m[(m["t"] >= t0) & (m["t"] <= t1)]
        if max_samples is not None and len(sel) > max_samples:
            sel = sel[np.linspace(0, len(sel) - 1, max_samples).astype(np.int64)]
        return MocapTrack(
            t=sel["t"].copy(),
            pos=np.stack([sel["x"], sel["y"], sel["z"]], axis=1),
            tracked=sel["tracked"] > 0.5,
        )

    def close(self) -> None:
        self._fh.close()


def _safe_name(body: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in body)[:64] or "_"


class PoseStores:
    """One :class:`PoseStore` per body name, under ``directory``; at most ``max_bodies`` of them."""

    def __init__(self, directory: Path, max_bodies: int = MAX_BODIES) -> None:
        self.directory = directory
        self.max_bodies = max_bodies
        self._stores: dict[str, PoseStore] = {}

    def _path(self, safe: str) -> Path:
        return self.directory / f"poses-{safe}.bin"

    def store(self, body: str) -> PoseStore:
        """The store of ``body``, opened (or created) on first use.

        :raises WireError: when it would be a store beyond ``max_bodies``.
        """
        safe = _safe_name(body)
        if safe not in self._stores:
            if len(self._stores) >= self.max_bodies:
                raise WireError(
                    f"pose for body {body[:64]!r} dropped: the learner keeps poses of {self.max_bodies} "
                    f"bodies at most ({', '.join(sorted(self._stores))[:200]})"
                )
            self._stores[safe] = PoseStore(self._path(safe))
        return self._stores[safe]

    def track(self, body: str, t0: float, t1: float, max_samples: int | None = None) -> MocapTrack:
        """The samples of ``body`` in [t0, t1]; empty for a body never streamed (nothing is created)."""
        safe = _safe_name(body)
        if safe not in self._stores and not self._path(safe).exists():
            return MocapTrack.empty()
        try:
            store = self.store(body)
        except WireError:
            return MocapTrack.empty()
        return store.track(t0, t1, max_samples)

    def add(self, pose: dict[str, Any]) -> None:
        """Store a streamed pose. :raises WireError: for a malformed one or one body too many."""
        p = Pose.from_message(pose)
        self.store(p.body_key).add(p)

    def close(self) -> None:
        for store in self._stores.values():
            store.close()
