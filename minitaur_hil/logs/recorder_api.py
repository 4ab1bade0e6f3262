"""The recorder interface shared by the thread and the process writer, and a factory for either."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol


@dataclass
class RecorderStats:
    """A snapshot of a recorder's counters."""

    accepted: int
    written: int
    drops: int
    drops_by_channel: dict[str, int]
    queue_high_water: int
    files_completed: list[Path] = field(default_factory=list)
    error: str | None = None


class Recorder(Protocol):
    """What the control side uses of a recorder: :class:`EpisodeRecorder` or ``ProcessEpisodeRecorder``."""

    def log(self, channel: str, t_ns: int, message: dict[str, Any]) -> bool: ...

    def log_can(
        self, t_ns: int, arbitration_id: int, data: bytes, is_extended: bool = False, is_rx: bool = True
    ) -> bool: ...

    def start_episode(self, index: int, *, t_ns: int | None = None) -> None: ...

    def end_episode(self, summary: Mapping[str, Any] | None = None, *, t_ns: int | None = None) -> None: ...

    def flush(self, timeout: float | None = 10.0) -> bool: ...

    def close(self, timeout: float | None = 30.0) -> None: ...

    @property
    def drops(self) -> int: ...

    @property
    def stats(self) -> RecorderStats: ...


def open_recorder(
    episodes_dir: Path | str,
    attachments: Mapping[str, bytes] | None = None,
    metadata: Mapping[str, str] | None = None,
    *,
    writer: Literal["thread", "process"] = "thread",
    **settings: Any,
) -> Recorder:
    """An :class:`EpisodeRecorder` (``writer="thread"``) or a ``ProcessEpisodeRecorder`` (``"process"``:
    encoding and disk writes in their own process, for a real-time loop that must not share the GIL)."""
    if writer == "thread":
        from minitaur_hil.logs.recorder import EpisodeRecorder

        return EpisodeRecorder(episodes_dir, attachments, metadata, **settings)
    if writer == "process":
        from minitaur_hil.logs.process_recorder import ProcessEpisodeRecorder

        return ProcessEpisodeRecorder(episodes_dir, attachments, metadata, **settings)
    raise ValueError(f"writer must be 'thread' or 'process', got {writer!r}")
