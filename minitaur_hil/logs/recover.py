"""Salvage an MCAP file cut short by a crash into a valid, indexed MCAP file.

A killed writer leaves a file without summary or footer, and its tail may hold half a chunk. The seeking
reader cannot open it (it looks for the footer), so recovery is a linear record scan with CRC checks that
stops at the first record it cannot read (``EndOfFile``, ``struct.error``, a CRC or decompression error):
every complete chunk before it is kept, a partial record is never yielded. The salvaged records are re-written
through a fresh ``Writer`` (schema and channel ids re-mapped), which adds the summary and indexes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, DataEnd, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from minitaur_hil.durable import fsync_dir
from minitaur_hil.logs.mcap_file import LIBRARY, PART_SUFFIX, free_log_path

log = logging.getLogger(__name__)

DAMAGED_DIR = "damaged"
RECOVERING_SUFFIX = ".recovering"
#: A ``.part`` modified this recently (s) may belong to a running recorder, which flushes it every 0.5 s:
#: moving it away would lose its end, so ``plan_recovery`` leaves it unless asked.
LIVE_WINDOW_S = 3.0


@dataclass
class ScanResult:
    """What a linear scan of a (possibly truncated) file reached."""

    complete: bool = False  # the scan reached DataEnd: no message, attachment or metadata was cut off
    finished: bool = False  # the summary and footer are there too: a properly finished, indexed file
    error: str | None = None  # why the scan stopped early
    records: int = 0
    header: bool = False


def scan_records(path: Path, result: ScanResult) -> Iterator[McapRecord]:
    """Yield the records of ``path`` in file order, stopping quietly at a truncated or corrupt tail.

    ``result`` is filled as the scan goes: after the iterator ends it says whether the file was complete.
    """
    with path.open("rb") as stream:
        reader = StreamReader(stream, validate_crcs=True, record_size_limit=1 << 31)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 -- EndOfFile, struct.error, CRC, zstd: the tail that did not make it
                result.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            result.records += 1
            if isinstance(record, Header):
                result.header = True
            if isinstance(record, Footer):
                result.complete = result.finished = True
                return
            if isinstance(record, DataEnd):
                result.complete = True
            if not result.complete:  # the summary section repeats schemas and channels: skip it
                yield record


@dataclass
class RecoveryReport:
    """The outcome of one recovery."""

    source: Path
    output: Path | None
    messages: int = 0
    channels: int = 0
    schemas: int = 0
    attachments: int = 0
    metadata: int = 0
    complete: bool = False  # the source was not truncated at all
    error: str | None = None
    last_log_time_ns: int | None = None

    @property
    def lossy(self) -> bool:
        return not self.complete


def default_output(source: Path) -> Path:
    """``X.mcap.part`` -> ``X.mcap``; ``X.mcap`` -> ``X.recovered.mcap``; never an existing file."""
    name = source.name
    if name.endswith(".mcap" + PART_SUFFIX):
        stem = name[: -len(".mcap" + PART_SUFFIX)]
        plain = source.parent / f"{stem}.mcap"
        if not plain.exists():  # the source itself is the only ".part" of that name: the name is free
            return plain
    elif name.endswith(".mcap"):
        stem = name[: -len(".mcap")] + ".recovered"
    else:
        stem = name + ".recovered"
    return free_log_path(source.parent, stem)


def recover_file(source: Path | str, output: Path | str | None = None) -> RecoveryReport:
    """Copy every readable record of ``source`` into ``output`` (default :func:`default_output`).

    The output is written as ``X.mcap.recovering`` and renamed when finished; an existing output is never replaced.
    Returns a report; ``report.output`` is None when not even the header could be read (nothing written).
    """
    source = Path(source)
    target = default_output(source) if output is None else Path(output)
    if target.exists():
        raise FileExistsError(f"{target} exists; recovery never overwrites a log")
    report = RecoveryReport(source=source, output=None)
    scan = ScanResult()
    part = target.with_name(target.name + RECOVERING_SUFFIX)  # not ".part": that may be the source itself
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    with part.open("xb") as stream:
        writer = Writer(stream, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"{LIBRARY} (recovered by log recover)")
        for record in scan_records(source, scan):
            _copy_record(writer, record, schema_ids, channel_ids, report)
        report.complete = scan.complete
        report.error = scan.error
        if not scan.header:
            stream.close()
            part.unlink()
            report.error = report.error or "no MCAP header"
            return report
        writer.add_metadata(
            "recovery",
            {
                "source": source.name,
                "complete": str(scan.complete).lower(),
                "stopped_at": scan.error or "",
                "messages": str(report.messages),
                "recovered_at_ns": str(time.time_ns()),
            },
        )
        writer.finish()  # type: ignore[no-untyped-call]
        stream.flush()
    part.rename(target)
    fsync_dir(target.parent)
    report.output = target
    log.info(
        "recovered %d messages from %s into %s (%s)",
        report.messages,
        source,
        target,
        "complete" if scan.complete else f"tail lost: {scan.error}",
    )
    return report


def _copy_record(
    writer: Writer,
    record: McapRecord,
    schema_ids: dict[int, int],
    channel_ids: dict[int, int],
    report: RecoveryReport,
) -> None:
    if isinstance(record, Schema):
        if record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            report.schemas += 1
    elif isinstance(record, Channel):
        if record.id not in channel_ids:
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata
            )
            report.channels += 1
    elif isinstance(record, Message):
        channel_id = channel_ids.get(record.channel_id)
        if channel_id is None:  # a message whose channel record was lost cannot be decoded: skip it
            return
        writer.add_message(
            channel_id=channel_id,
            log_time=record.log_time,
            data=record.data,
            publish_time=record.publish_time,
            sequence=record.sequence,
        )
        report.messages += 1
        last = report.last_log_time_ns
        report.last_log_time_ns = record.log_time if last is None else max(last, record.log_time)
    elif isinstance(record, Attachment):
        writer.add_attachment(
            create_time=record.create_time,
            log_time=record.log_time,
            name=record.name,
            media_type=record.media_type,
            data=record.data,
        )
        report.attachments += 1
    elif isinstance(record, Metadata):
        writer.add_metadata(record.name, dict(record.metadata))
        report.metadata += 1


def recover_leftovers(episodes_dir: Path | str) -> list[RecoveryReport]:
    """Recover every ``*.mcap.part`` in ``episodes_dir``; each original moves to ``damaged/`` afterwards.

    The original is kept (never deleted) so that a second look with other tools stays possible.
    """
    directory = Path(episodes_dir)
    reports: list[RecoveryReport] = []
    for part in sorted(directory.glob("*.mcap" + PART_SUFFIX)):
        try:
            report = recover_file(part)
        except Exception as exc:  # noqa: BLE001 -- one bad file must not stop the others
            log.error("could not recover %s: %s", part, exc)
            reports.append(RecoveryReport(source=part, output=None, error=str(exc)))
            continue
        keep_damaged(part)
        reports.append(report)
    return reports


def keep_damaged(source: Path) -> Path:
    """Move a recovered original into ``damaged/`` beside it (never over another kept original); its new path."""
    damaged = source.parent / DAMAGED_DIR
    damaged.mkdir(exist_ok=True)
    target = _free_path(damaged / source.name)
    source.rename(target)
    return target


def is_finished(path: Path) -> bool:
    """The file is a finished MCAP log (summary and footer intact): there is nothing to recover in it."""
    scan = ScanResult()
    for _ in scan_records(path, scan):
        pass
    return scan.finished


@dataclass(frozen=True)
class RecoveryPlan:
    """What ``log recover PATH`` salvages (:func:`plan_recovery`)."""

    #: The files to recover, in name order.
    sources: list[Path]
    #: ``.part`` files left alone: written to within :data:`LIVE_WINDOW_S`, a recorder may still be running.
    live: list[Path]
    #: PATH is one finished, indexed log: nothing to recover.
    finished: bool = False


def plan_recovery(
    path: Path, *, include_live: bool = False, output_given: bool = False, now: float | None = None
) -> RecoveryPlan:
    """The files to recover for PATH: every ``.mcap.part`` of a run directory or its ``episodes/`` folder
    (those written to within :data:`LIVE_WINDOW_S` of ``now`` only with ``include_live``), or the one file
    given, unless it is a finished log and no other output was asked for (``output_given``).

    :raises FileNotFoundError: PATH does not exist, or is a folder that holds no logs.
    """
    from minitaur_hil.logs.reader import log_files

    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not path.is_dir():
        if not path.name.endswith(PART_SUFFIX) and not output_given and is_finished(path):
            return RecoveryPlan([], [], finished=True)
        return RecoveryPlan([path], [])
    parts = [p for p in log_files(path, include_partial=True) if p.name.endswith(PART_SUFFIX)]
    if include_live:
        return RecoveryPlan(parts, [])
    t = time.time() if now is None else now
    live = [p for p in parts if t - p.stat().st_mtime < LIVE_WINDOW_S]
    return RecoveryPlan([p for p in parts if p not in live], live)


def _free_path(path: Path) -> Path:
    n = 0
    candidate = path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}.{n}")
    return candidate


def describe(report: RecoveryReport) -> dict[str, Any]:
    """The report as plain values (for JSON output and tables)."""
    return {
        "source": str(report.source),
        "output": str(report.output) if report.output else None,
        "messages": report.messages,
        "channels": report.channels,
        "attachments": report.attachments,
        "metadata": report.metadata,
        "complete": report.complete,
        "error": report.error,
    }
