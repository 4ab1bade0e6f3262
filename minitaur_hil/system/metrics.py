"""Append-only CSV metrics that survive a crash: a header once, a flushed line per row."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any


class CsvLog:
    """Rows with fixed columns; reopening an existing file appends (the header must match)."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = tuple(columns)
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
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))
