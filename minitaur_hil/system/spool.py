"""Durable on-disk stores of episode envelopes: the collector's outbox and the learner's inbox.

Both write each envelope to its own file through a temporary name, fsync and rename, so a kill -9 leaves
either the whole file or none of it. The collector's :class:`Spool` keeps an episode until the learner has
acknowledged it; the learner's :class:`Inbox` is the run's source of truth for collected data (the replay
buffer can always be rebuilt from it) and deduplicates by (collector_id, seq).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from minitaur_hil.system.wire import WireError, pack, unpack

_SAFE_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_collector_id(collector_id: str) -> str:
    """Collector ids name files, so they are restricted to a safe alphabet."""
    if not _SAFE_ID.match(collector_id):
        raise ValueError(f"collector id {collector_id!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return collector_id


def write_atomic(path: Path, payload: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(payload)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class Spool:
    """The collector's outbox: episodes not yet acknowledged by the learner, oldest first."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        for stale in directory.glob("*.tmp"):
            stale.unlink()

    def _path(self, seq: int) -> Path:
        return self.directory / f"{seq:010d}.msgpack"

    def put(self, seq: int, envelope: dict[str, object]) -> None:
        write_atomic(self._path(seq), pack(envelope))

    def ack(self, seq: int) -> None:
        self._path(seq).unlink(missing_ok=True)

    def pending(self) -> list[int]:
        return sorted(int(p.stem) for p in self.directory.glob("*.msgpack") if p.stem.isdigit())

    def load(self, seq: int) -> bytes:
        return self._path(seq).read_bytes()

    def next_seq(self, floor: int = 0) -> int:
        """A sequence number above every spooled one (the collector also persists its own counter)."""
        pending = self.pending()
        return max([floor, *(s + 1 for s in pending)])

    def __len__(self) -> int:
        return len(self.pending())


class Inbox:
    """The learner's durable store of accepted episodes, in arrival order."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        for stale in directory.glob("*.tmp"):
            stale.unlink()
        self._seen: set[tuple[str, int]] = set()
        self._files: list[Path] = []
        for path in sorted(directory.glob("*.msgpack")):
            key = self._parse(path)
            if key is not None:
                self._seen.add(key)
                self._files.append(path)

    @staticmethod
    def _parse(path: Path) -> tuple[str, int] | None:
        parts = path.stem.split("__")
        if len(parts) != 3 or not parts[0].isdigit() or not parts[2].isdigit():
            return None
        return parts[1], int(parts[2])

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key in self._seen

    def __len__(self) -> int:
        return len(self._files)

    def accept(self, collector_id: str, seq: int, envelope: dict[str, object]) -> bool:
        """Store an episode; returns False (and stores nothing) for a duplicate."""
        check_collector_id(collector_id)
        if (collector_id, seq) in self._seen:
            return False
        path = self.directory / f"{len(self._files):08d}__{collector_id}__{seq:010d}.msgpack"
        write_atomic(path, pack(envelope))
        self._seen.add((collector_id, seq))
        self._files.append(path)
        return True

    def read(self, position: int) -> dict[str, object]:
        """The envelope accepted at ``position`` (0-based arrival order)."""
        try:
            return unpack(self._files[position].read_bytes())
        except OSError as exc:
            raise WireError(f"inbox file {self._files[position]} unreadable: {exc}") from exc
