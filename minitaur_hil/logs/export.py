"""Export a log file: one CSV per channel, and the raw CAN frames as a candump log.

CSV columns are ``log_time_ns`` then the message's fields flattened with Foxglove's path syntax
(``q[3]``, ``terms.forward``, ``timestamp.sec``), in order of first appearance; a field missing from a message
is an empty cell, a NaN (``null`` in the log) is ``nan``.

The candump log is the ``candump -L`` format: ``(SECONDS.MICROS) IFACE ID#DATA`` with a 3-digit id for
standard and an 8-digit id for extended frames, plus `` R`` / `` T`` for the direction (as python-can's
``CanutilsLogWriter`` writes; can-utils' ``canplayer`` and ``log2asc`` ignore or read it).
python-can's ``can.LogReader("x.log")`` reads it back.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from minitaur_hil.logs import channels
from minitaur_hil.logs.codec import can_frame_payload
from minitaur_hil.logs.reader import LogFile, read_episode


def flatten(value: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Flatten nested dicts and lists into ``{"a.b": 1, "q[0]": 0.1}``."""
    out = {} if out is None else out
    if isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), out)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            flatten(item, f"{prefix}[{i}]", out)
    else:
        out[prefix] = value
    return out


def _cell(value: Any) -> str:
    if value is None:
        return "nan"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else "nan"
    return str(value)


def csv_name(topic: str) -> str:
    """``/motors`` -> ``motors.csv``; ``/a/b`` -> ``a_b.csv``."""
    return (topic.strip("/").replace("/", "_") or "root") + ".csv"


def export_csv(log: LogFile | Path | str, out_dir: Path | str) -> dict[str, Path]:
    """Write one CSV per channel that has messages into ``out_dir``; returns the paths by topic."""
    log = log if isinstance(log, LogFile) else read_episode(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for topic, messages in log.messages.items():
        if not messages:
            continue
        rows = [flatten(m.data) for m in messages]
        columns: dict[str, None] = {}
        for row in rows:
            columns.update(dict.fromkeys(row))
        path = out / csv_name(topic)
        with path.open("w", newline="", encoding="utf-8") as stream:
            writer = csv.writer(stream)
            writer.writerow(["log_time_ns", *columns])
            for message, row in zip(messages, rows, strict=True):
                writer.writerow(
                    [str(message.log_time_ns), *(_cell(row[c]) if c in row else "" for c in columns)]
                )
        written[topic] = path
    return written


def candump_line(t_ns: int, interface: str, message: dict[str, Any], *, direction: bool = True) -> str:
    """One ``candump -L`` line for a decoded ``/can`` message (timestamp from ``t_ns``, exact to 1 µs)."""
    sec, rest = divmod(int(t_ns), 1_000_000_000)
    arbitration_id = int(message["id"])
    ident = f"{arbitration_id:08X}" if message.get("extended") else f"{arbitration_id:03X}"
    line = f"({sec}.{rest // 1000:06d}) {interface} {ident}#{can_frame_payload(message).hex().upper()}"
    if direction:
        line += " R" if message.get("rx", True) else " T"
    return line


def export_candump(
    log: LogFile | Path | str, out_file: Path | str, *, interface: str = "can0", direction: bool = True
) -> int:
    """Write the ``/can`` frames in log-time order as a candump log; returns the number of frames."""
    if not interface or any(c.isspace() for c in interface):
        raise ValueError(f"interface name must be non-empty without spaces, got {interface!r}")
    log = log if isinstance(log, LogFile) else read_episode(log, topics=[channels.CAN])
    frames = log.messages.get(channels.CAN, [])
    path = Path(out_file)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="ascii", newline="\n") as stream:
        for message in frames:
            stream.write(
                candump_line(message.log_time_ns, interface, message.data, direction=direction) + "\n"
            )
    return len(frames)
