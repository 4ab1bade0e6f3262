"""Append-only CSV metrics that survive a crash: a header once, a flushed line per row."""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

log = logging.getLogger(__name__)


def drop_partial_line(path: Path) -> int:
    """Cut a last line that a crash left without its newline; returns the bytes dropped (0: none).

    Rows are appended a flushed line at a time, so only the last one can be partial. Appending to it would glue
    the next row onto it (one row of twice the columns, two episodes merged), so it goes, with a warning.
    """
    try:
        with path.open("rb+") as fh:
            size = fh.seek(0, os.SEEK_END)
            if size == 0:
                return 0
            fh.seek(size - 1)
            if fh.read(1) == b"\n":
                return 0
            keep = size
            while keep > 0:  # back to the previous newline, in blocks
                start = max(0, keep - 4096)
                fh.seek(start)
                block = fh.read(keep - start)
                cut = block.rfind(b"\n")
                if cut >= 0:
                    keep = start + cut + 1
                    break
                keep = start
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
    except FileNotFoundError:
        return 0
    dropped = size - keep
    log.warning("%s ended in a partial line (%d bytes, cut off by a crash): dropped it", path, dropped)
    return dropped


class CsvLog:
    """Rows with fixed columns; reopening an existing file appends (the header must match)."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = tuple(columns)
        drop_partial_line(path)
        exists = path.exists() and path.stat().st_size > 0
        if exists:
            with path.open(newline="") as fh:
                header = next(csv.reader(fh), [])
            if tuple(header) != self.columns:
                raise ValueError(f"{path} has columns {header}, expected {list(self.columns)}")
        self._fh: IO[str] | None = path.open("a", newline="")
        self._writer = csv.writer(self._fh)
        if not exists:
            self._writer.writerow(self.columns)
            self._fh.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        if self._fh is None:
            raise ValueError(f"{self.path} is closed")
        self._writer.writerow([_fmt(row.get(c, "")) for c in self.columns])
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return value


def read_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a metrics CSV as dicts; a row whose field count is not the header's (a line cut by a crash,
    or two glued together) is left out with a warning, never read as shifted columns."""
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, [])
        rows, bad = [], []
        for fields in reader:
            if len(fields) == len(header):
                rows.append(dict(zip(header, fields, strict=True)))
            else:
                bad.append(reader.line_num)
    if bad:
        log.warning("%s: %d row(s) with the wrong number of fields left out (lines %s)", path, len(bad),
                    ", ".join(map(str, bad[:5])) + (", ..." if len(bad) > 5 else ""))  # fmt: skip
    return rows
