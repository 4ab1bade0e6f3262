"""Read episode logs back: messages per channel, attachments, metadata, episode spans.

A finished file is read through its summary (channel counts, indexes); a ``.part`` file or one cut short by a
crash is read by the same linear salvage scan that ``log recover`` uses, so every complete chunk is seen.
Per-episode arrays for rebuilding the replay buffer live in :mod:`minitaur_hil.logs.episodes`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Message, Metadata, Schema

from minitaur_hil.logs import channels
from minitaur_hil.logs.codec import decode_message
from minitaur_hil.logs.mcap_file import PART_SUFFIX
from minitaur_hil.logs.recover import ScanResult, scan_records


@dataclass(frozen=True)
class LoggedMessage:
    """One decoded message."""

    topic: str
    log_time_ns: int
    sequence: int
    data: dict[str, Any]


@dataclass(frozen=True)
class ChannelInfo:
    """A channel as declared in the file."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    metadata: dict[str, str]


@dataclass(frozen=True)
class EpisodeSpan:
    """One episode in a file, from its ``/episode`` markers. ``end_ns`` is None when the end was lost."""

    index: int
    start_ns: int
    end_ns: int | None
    summary: dict[str, Any]

    def contains(self, t_ns: int) -> bool:
        return t_ns >= self.start_ns and (self.end_ns is None or t_ns <= self.end_ns)


@dataclass
class LogFile:
    """The content of one log file.

    :ivar complete: every record of the data section was read (nothing lost); False for a cut-off tail.
    :ivar finished: the summary and footer are there too (a properly finished, indexed file).
    :ivar error: why the scan stopped early (the truncated tail).
    """

    path: Path
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    finished: bool = False
    error: str | None = None
    undecodable: int = 0
    counts: dict[str, int] = field(default_factory=dict)  # every message, decoded or not
    time_range: dict[str, tuple[int, int]] = field(default_factory=dict)  # first, last log time per topic

    def topic(self, name: str) -> list[dict[str, Any]]:
        """The decoded messages of ``name`` in log-time order (empty if none)."""
        return [m.data for m in self.messages.get(name, [])]

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    @property
    def start_ns(self) -> int | None:
        return min((first for first, _ in self.time_range.values()), default=None)

    @property
    def end_ns(self) -> int | None:
        return max((last for _, last in self.time_range.values()), default=None)

    @property
    def duration_s(self) -> float:
        start, end = self.start_ns, self.end_ns
        return 0.0 if start is None or end is None else (end - start) / 1e9

    @property
    def episodes(self) -> list[EpisodeSpan]:
        """Episodes in this file, in order, from the ``/episode`` start and end markers."""
        spans: list[EpisodeSpan] = []
        open_index: int | None = None
        open_start = 0
        for message in self.messages.get(channels.EPISODE, []):
            event, index = message.data.get("event"), message.data.get("episode")
            if not isinstance(index, int):
                continue
            if event == "start":
                if open_index is not None:
                    spans.append(EpisodeSpan(open_index, open_start, None, {}))
                open_index, open_start = index, message.log_time_ns
            elif event == "end" and open_index == index:
                summary = message.data.get("summary")
                spans.append(
                    EpisodeSpan(
                        index, open_start, message.log_time_ns, summary if isinstance(summary, dict) else {}
                    )
                )
                open_index = None
        if open_index is not None:
            spans.append(EpisodeSpan(open_index, open_start, None, {}))
        return spans

    @property
    def recorder_drops(self) -> int:
        """Messages the recorder dropped while writing this file (from its metadata; 0 if unknown)."""
        record = self.metadata.get("recorder")
        if record is not None and "drops" in record:
            return int(json.loads(record["drops"]))
        return sum(int(span.summary.get("recorder_drops", 0) or 0) for span in self.episodes)


def read_episode(path: Path | str, topics: Iterable[str] | None = None) -> LogFile:
    """Read one log file (finished, ``.part`` or truncated) into memory.

    :param topics: only decode these topics (all when None); attachments and metadata are always read.
    """
    path = Path(path)
    wanted = None if topics is None else set(topics)
    result = LogFile(path=path)
    scan = ScanResult()
    schemas: dict[int, Schema] = {}
    channel_by_id: dict[int, Channel] = {}
    for record in scan_records(path, scan):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channel_by_id[record.id] = record
            schema = schemas.get(record.schema_id)
            result.channels[record.topic] = ChannelInfo(
                topic=record.topic,
                message_encoding=record.message_encoding,
                schema_name=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                schema=schema.data if schema else b"",
                metadata=dict(record.metadata),
            )
        elif isinstance(record, Message):
            channel = channel_by_id.get(record.channel_id)
            if channel is None:
                continue
            topic = channel.topic
            result.counts[topic] = result.counts.get(topic, 0) + 1
            first, last = result.time_range.get(topic, (record.log_time, record.log_time))
            result.time_range[topic] = (min(first, record.log_time), max(last, record.log_time))
            if wanted is not None and topic not in wanted:
                continue
            try:
                data = decode_message(record.data)
            except (ValueError, TypeError):
                result.undecodable += 1
                continue
            result.messages.setdefault(channel.topic, []).append(
                LoggedMessage(channel.topic, record.log_time, record.sequence, data)
            )
        elif isinstance(record, Attachment):
            result.attachments[record.name] = record.data
        elif isinstance(record, Metadata):
            result.metadata[record.name] = dict(record.metadata)
    for messages in result.messages.values():
        messages.sort(key=lambda m: (m.log_time_ns, m.sequence))
    result.complete = scan.complete
    result.finished = scan.finished
    result.error = scan.error
    return result


def log_files(path: Path | str, *, include_partial: bool = False) -> list[Path]:
    """The log files of a run directory, its ``episodes/`` folder, or a single file, in name order.

    ``.part`` files (an episode being written, or a crash not yet recovered) are included on request.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    folder = path / "episodes" if (path / "episodes").is_dir() else path
    if not folder.is_dir():
        raise FileNotFoundError(f"{path} is neither a log file, a run directory nor an episodes/ folder")
    files = list(folder.glob("*.mcap"))
    if include_partial:
        files += list(folder.glob("*.mcap" + PART_SUFFIX))
    return sorted(files, key=lambda p: p.name)
