"""The caller's side of both recorders (thread writer and process writer): never blocks, never encodes.

Each call appends one tuple to a bounded deque (atomic under the GIL) and returns; when the deque is full the
message is dropped and counted per channel. Subclasses own the deque's consumer and ``_control``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

from minitaur_hil.logs import channels
from minitaur_hil.logs.recorder_api import RecorderStats

#: Drop reason of a message logged after ``close()``.
DROP_CLOSED = "<closed>"


class QueueFront:
    """``log`` / ``log_can`` / ``start_episode`` / ``end_episode`` over a bounded deque."""

    _queue: deque[tuple[Any, ...]]
    _max_queue: int
    _closed: bool
    _accepted: int
    _drops: dict[str, int]
    _drop_lock: threading.Lock
    _completed: list[Path]
    _high_water: int
    _error: str | None

    def close(self, timeout: float | None = 30.0) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _written_count(self) -> int:
        """Messages on disk so far (the writer's count)."""
        raise NotImplementedError

    def _writer_drops(self) -> dict[str, int]:
        """Drops the writer counted beyond this side's (none for a writer thread that shares ``_drops``)."""
        return {}

    @property
    def drops(self) -> int:
        """Messages lost so far (full queue, closed recorder, write errors)."""
        return sum(self.drops_by_channel.values())

    @property
    def drops_by_channel(self) -> dict[str, int]:
        merged = self._writer_drops()
        for key, count in self._drops.items():
            merged[key] = merged.get(key, 0) + count
        return merged

    @property
    def completed_files(self) -> list[Path]:
        """Finished files, in the order they were renamed."""
        return list(self._completed)

    @property
    def stats(self) -> RecorderStats:
        return RecorderStats(
            accepted=self._accepted,
            written=self._written_count(),
            drops=self.drops,
            drops_by_channel=self.drops_by_channel,
            queue_high_water=self._high_water,
            files_completed=self.completed_files,
            error=self._error,
        )

    def log(self, channel: str, t_ns: int, message: dict[str, Any]) -> bool:
        """Queue ``message`` on ``channel`` at ``t_ns`` (ns, common clock). Returns False when dropped.

        The recorder takes ownership of ``message`` (and of any numpy array in it): do not change it
        afterwards. ``timestamp`` is filled from ``t_ns`` when absent.
        """
        if self._closed or len(self._queue) >= self._max_queue:
            self._drop(DROP_CLOSED if self._closed else channel)
            return False
        self._queue.append(("m", channel, t_ns, message))
        self._accepted += 1
        return True

    def log_can(
        self, t_ns: int, arbitration_id: int, data: bytes, is_extended: bool = False, is_rx: bool = True
    ) -> bool:
        """Queue one raw CAN frame for ``/can``. Returns False when dropped."""
        if self._closed or len(self._queue) >= self._max_queue:
            self._drop(DROP_CLOSED if self._closed else channels.CAN)
            return False
        payload = data if isinstance(data, bytes) else bytes(data)
        self._queue.append(("c", t_ns, arbitration_id, payload, is_extended, is_rx))
        self._accepted += 1
        return True

    def start_episode(self, index: int, *, t_ns: int | None = None) -> None:
        """Mark the start of episode ``index``; opens a new file when the current one is full."""
        self._control(("s", int(index), time.time_ns() if t_ns is None else t_ns))

    def end_episode(self, summary: Mapping[str, Any] | None = None, *, t_ns: int | None = None) -> None:
        """Mark the end of the current episode with its ``summary`` (return, length, end reason, ...).

        The file is flushed and fsynced; it is finished and renamed when it holds ``episodes_per_file``.
        """
        self._control(("e", dict(summary or {}), time.time_ns() if t_ns is None else t_ns))

    def _drop(self, reason: str, count: int = 1) -> None:
        with self._drop_lock:  # only on the (rare) drop path; also correct when several threads log
            self._drops[reason] = self._drops.get(reason, 0) + count

    def _control(self, item: tuple[Any, ...]) -> None:
        raise NotImplementedError
