"""The learner's record of the poses a mocap job streamed, for episodes whose collector had no mocap of its own.

One store per rigid body (``PoseStores``), so several robots under one mocap system never share a track.
Poses arrive only while the learner runs: an episode spooled while it was away needs the collector's own
mocap. Every pose is appended to ``mocap_poses.bin`` (fixed 40-byte little-endian records: t, x, y, z, tracked) so a
learner restart keeps them; :meth:`track` returns the samples in a time window as a :class:`MocapTrack`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from minitaur_hil.system.episode import MocapTrack

_RECORD = np.dtype([("t", "<f8"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("tracked", "<f8")])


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
        self._fh = path.open("ab")
        self._merged: np.ndarray | None = None

    def add(self, pose: dict[str, Any]) -> None:
        pos = np.asarray(pose.get("pos", (np.nan, np.nan, np.nan)), dtype=np.float64).reshape(3)
        rec = np.array(
            [(float(pose["t"]), pos[0], pos[1], pos[2], float(bool(pose.get("tracked"))))], _RECORD
        )
        self._fh.write(rec.tobytes())
        self._fh.flush()
        self._chunks.append(rec)
        self._merged = None

    def __len__(self) -> int:
        return sum(len(c) for c in self._chunks)

    def track(self, t0: float, t1: float) -> MocapTrack:
        if self._merged is None:
            merged = np.concatenate(self._chunks) if self._chunks else np.zeros(0, _RECORD)
            self._merged = np.sort(merged, order="t")
            self._chunks = [self._merged]
        m = self._merged
        sel = m[(m["t"] >= t0) & (m["t"] <= t1)]
        return MocapTrack(
            t=sel["t"].copy(),
            pos=np.stack([sel["x"], sel["y"], sel["z"]], axis=1),
            tracked=sel["tracked"] > 0.5,
        )

    def close(self) -> None:
        self._fh.close()


class PoseStores:
    """One :class:`PoseStore` per body name, under ``directory``."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._stores: dict[str, PoseStore] = {}

    def store(self, body: str) -> PoseStore:
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in body)[:64] or "_"
        if safe not in self._stores:
            self._stores[safe] = PoseStore(self.directory / f"poses-{safe}.bin")
        return self._stores[safe]

    def add(self, pose: dict[str, Any]) -> None:
        self.store(str(pose.get("body_key", ""))).add(pose)

    def close(self) -> None:
        for store in self._stores.values():
            store.close()
