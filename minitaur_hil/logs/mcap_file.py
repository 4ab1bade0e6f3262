"""One MCAP log file being written: ``NNNNNN.mcap.part`` until :meth:`LogFileWriter.finish` renames it.

Used only from the recorder's writer thread. What reaches the disk when: the header, attachments and metadata
are written straight through (``Writer.add_attachment`` flushes its record builder); schemas, channels and
messages go into the chunk in progress, which reaches the disk when it overflows ``chunk_size`` or on
:meth:`flush`. A kill -9 therefore loses at most what came after the last flush.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from minitaur_hil.durable import fsync_dir
from minitaur_hil.logs.channels import CHANNELS, MESSAGE_ENCODING, SCHEMA_ENCODING

PART_SUFFIX = ".part"
LIBRARY = "minitaur-hil logs"
PROFILE = ""  # JSON-schema channels; no ROS profile

_MEDIA_TYPES = {
    ".dbc": "text/x-dbc",
    ".toml": "application/toml",
    ".json": "application/json",
    ".txt": "text/plain",
    ".yaml": "application/yaml",
    ".yml": "application/yaml",
}


def media_type(name: str) -> str:
    """A media type for an attachment, from its file name."""
    return _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def free_log_path(directory: Path, stem: str) -> Path:
    """``directory/stem.mcap``, or ``stem-1.mcap``, ``stem-2.mcap``... so that no record is overwritten.

    A name counts as taken when either the finished file or its ``.part`` exists.
    """
    candidate = directory / f"{stem}.mcap"
    n = 0
    while candidate.exists() or candidate.with_name(candidate.name + PART_SUFFIX).exists():
        n += 1
        candidate = directory / f"{stem}-{n}.mcap"
    return candidate


def stringify(values: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings only: keep strings, JSON-encode everything else."""
    out: dict[str, str] = {}
    for key, value in values.items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, default=str)
    return out


class LogFileWriter:
    """An MCAP file with every known channel registered, written as ``.part`` and renamed when finished."""

    def __init__(
        self,
        final_path: Path,
        *,
        attachments: dict[str, bytes],
        metadata: dict[str, str],
        chunk_size: int,
        fsync: bool,
    ) -> None:
        self.final_path = final_path
        self.part_path = final_path.with_name(final_path.name + PART_SUFFIX)
        self._fsync = fsync
        self._stream: IO[bytes] = self.part_path.open("xb")  # "x": never truncate an existing record
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.message_count = 0
        self.dirty = False
        self._writer.start(profile=PROFILE, library=LIBRARY)
        now = time.time_ns()
        for name, data in attachments.items():
            self._writer.add_attachment(
                create_time=now, log_time=now, name=name, media_type=media_type(name), data=data
            )
        if metadata:
            self._writer.add_metadata("run", metadata)
        for topic, spec in CHANNELS.items():
            schema_id = self._writer.register_schema(spec.schema_name, SCHEMA_ENCODING, spec.schema_bytes())
            self._channel_ids[topic] = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id, {"description": spec.description}
            )
        # The header and attachments reach the disk now; schemas and channels with the first chunk.
        self.flush()

    def channel_id(self, topic: str) -> int:
        """The channel id of ``topic``; an unknown topic gets a schemaless JSON channel on first use."""
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, 0, {"schemaless": "true"})
            self._channel_ids[topic] = channel_id
        return channel_id

    def add(self, topic: str, t_ns: int, data: bytes) -> None:
        channel_id = self.channel_id(topic)
        sequence = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = sequence + 1
        self._writer.add_message(
            channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence
        )
        self.message_count += 1
        self.dirty = True

    def add_metadata(self, name: str, values: dict[str, Any]) -> None:
        self._writer.add_metadata(name, stringify(values))
        self.dirty = True

    def flush(self) -> None:
        """Finish the chunk in progress and push it to the disk (fsync when enabled)."""
        self._writer.flush()  # type: ignore[no-untyped-call]
        if self._fsync:
            os.fsync(self._stream.fileno())
        self.dirty = False

    def finish(self) -> Path:
        """Write the summary and indexes, fsync, close and rename ``.part`` to the final name."""
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._stream.flush()
        if self._fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        self.part_path.rename(self.final_path)
        if self._fsync:
            fsync_dir(self.final_path.parent)
        return self.final_path

    def abandon(self) -> None:
        """Close without a summary after a write error; the ``.part`` stays for ``log recover``."""
        try:
            self._stream.flush()
        finally:
            self._stream.close()
