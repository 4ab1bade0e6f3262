"""Durable on-disk stores of episode envelopes: the collector's outbox and the learner's inbox.

Both write each envelope to its own file through a temporary name, fsync and rename, so a kill -9 leaves
either the whole file or none of it. The collector's :class:`Spool` keeps an episode until the learner has
acknowledged it; the learner's :class:`Inbox` is the run's source of truth for collected data (the replay
buffer can always be rebuilt from it) and deduplicates by (collector_id, seq).
"""

from __future__ import annotations

import re
from pathlib import Path

from minitaur_hil.durable import write_atomic  # also spool.write_atomic for callers (and tests that patch it)
from minitaur_hil.system.wire import WireError, pack, unpack

# A letter or digit first (so never "." or "..", a hidden file or an option), then letters, digits, _ . -
_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# Inbox files are POSITION__COLLECTOR__SEQ.msgpack; the id between the first and the last separator.
_INBOX_NAME = re.compile(r"(\d+)__(.+)__(\d+)")


class CollectorIdError(ValueError):
    """A collector id that cannot name the collector's files."""


def check_collector_id(collector_id: object) -> str:
    """Collector ids name files and directories (spool, logs, the learner's inbox), so they are restricted:
    1-64 characters of A-Z a-z 0-9 _ . -, starting with a letter or digit, without ``__`` (the inbox's
    separator) and not ending in ``_``."""
    if (
        not isinstance(collector_id, str)
        or not _SAFE_ID.fullmatch(collector_id)
        or "__" in collector_id
        or collector_id.endswith("_")
    ):
        shown = repr(collector_id)[:80]
        raise CollectorIdError(
            f"collector id {shown} must be 1-64 characters of A-Z a-z 0-9 _ . -, start with a letter or "
            "digit, hold no '__' and not end in '_'"
        )
    return collector_id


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
        """(collector id, seq) from a file name; every id :func:`check_collector_id` accepts parses back."""
        match = _INBOX_NAME.fullmatch(path.stem)
        if match is None:
            return None
        return match.group(2), int(match.group(3))

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key in self._seen

    def __len__(self) -> int:
        return len(self._files)

    def accept(self, collector_id: str, seq: int, envelope: dict[str, object]) -> bool:
        """Store an episode; returns False (and stores nothing) for a duplicate.

        :raises OSError: when it cannot be stored (a full disk): then nothing is stored, and the same episode
            may be offered again.
        """
        check_collector_id(collector_id)
        if not 0 <= seq < 2**63:
            raise WireError(f"sequence number {seq} out of range")
        if (collector_id, seq) in self._seen:
            return False
        path = self.directory / f"{len(self._files):08d}__{collector_id}__{seq:010d}.msgpack"
        payload = pack(envelope)
        try:
            write_atomic(path, payload)
        except OSError:
            # Renamed but not synced, say: not stored as far as anyone knows, so not left to be found later
            # under a position another episode will take.
            path.unlink(missing_ok=True)
            raise
        self._seen.add((collector_id, seq))
        self._files.append(path)
        return True

    def read(self, position: int) -> dict[str, object]:
        """The envelope accepted at ``position`` (0-based arrival order)."""
        try:
            return unpack(self._files[position].read_bytes())
        except OSError as exc:
            raise WireError(f"inbox file {self._files[position]} unreadable: {exc}") from exc
