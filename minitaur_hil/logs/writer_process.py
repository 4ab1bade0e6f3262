"""The writer process behind :class:`~minitaur_hil.logs.process_recorder.ProcessEpisodeRecorder`.

``python -m minitaur_hil.logs.writer_process``: reads msgpack items on stdin (the first is the recorder's
settings), feeds them to an ordinary :class:`EpisodeRecorder` in this process, and reports on stdout, one JSON
object a line: ``{"ready": ...}`` once, ``{"file": path}`` per finished file, ``{"ack": token, ...}`` after each
flush and ``{"closed": true, ...}`` at the end, each with the current counters. End of input (the parent
closed the pipe or died, even by kill -9) finishes the files normally: a crash of the control process loses
only what had not yet left it.

Items are msgpack arrays (``["m", channel, t_ns, message]``, ``["c", t_ns, id, data, extended, rx]``, ...)
in :mod:`minitaur_hil.msgpack_arrays`'s encoding (numpy arrays as checked raw bytes, never pickle).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.msgpack_arrays import unpacker

log = logging.getLogger("minitaur_hil.logs.writer_process")
_out_lock = threading.Lock()
_parent_gone = False
_MAX_BUFFER_BYTES = 64 * 1024 * 1024  # the largest item the pipe carries


def _report(payload: dict[str, Any]) -> None:
    line = json.dumps(payload, default=str) + "\n"
    global _parent_gone
    with _out_lock:
        if _parent_gone:
            return
        try:
            sys.stdout.write(line)
            sys.stdout.flush()
        except OSError:  # the parent died (its end of the pipe is closed): keep writing the log regardless
            _parent_gone = True


def _counters(rec: EpisodeRecorder) -> dict[str, Any]:
    stats = rec.stats
    return {
        "drops_by_channel": stats.drops_by_channel,
        "written": stats.written,
        "queue_high_water": stats.queue_high_water,
        "error": stats.error,
    }


def _dispatch(rec: EpisodeRecorder, item: list[Any]) -> bool:
    """Apply one item; True at the closing item. A malformed item is reported and skipped."""
    try:
        return _apply(rec, item)
    except (IndexError, TypeError, ValueError) as exc:  # ValueError: also msgpack_arrays.ArrayCodecError
        log.error("skipped a malformed item: %s", exc)
        return False


def _apply(rec: EpisodeRecorder, item: list[Any]) -> bool:
    kind = item[0]
    if kind == "m":
        rec.log(item[1], item[2], item[3])
    elif kind == "c":
        rec.log_can(item[1], item[2], item[3], item[4], item[5])
    elif kind == "s":
        rec.start_episode(item[1], t_ns=item[2])
    elif kind == "e":
        rec.end_episode(item[1], t_ns=item[2])
    elif kind == "f":
        rec.flush(60.0)
        _report({"ack": item[1], **_counters(rec)})
    elif kind == "x":
        return True
    else:
        raise ValueError(f"unknown item kind {kind!r}")
    return False


def main() -> int:
    logging.basicConfig(level=logging.WARNING, format="log writer process: %(levelname)s %(message)s")
    # The parent decides when the log ends: a Ctrl-C or a hangup (a dropped ssh session) reaches the whole
    # process group, and the parent first parks the robot and hands over the episode in progress.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # finish the files, then go
    stream = unpacker(max_buffer_bytes=_MAX_BUFFER_BYTES)
    items = iter(stream)
    config: dict[str, Any] | None = None
    while config is None:
        chunk = os.read(0, 1 << 16)
        if not chunk:
            return 2
        stream.feed(chunk)
        for first in items:
            config = first[1]
            break
    rec = EpisodeRecorder(
        Path(config.pop("episodes_dir")),
        config.pop("attachments"),
        config.pop("metadata"),
        on_file_complete=lambda path: _report({"file": str(path)}),
        **config,
    )
    _report({"ready": True, "recovered": [str(p) for p in rec.recovered], "pid": os.getpid()})
    try:
        closing = False
        for item in items:  # items that came with the config
            closing = closing or _dispatch(rec, item)
        while not closing:
            chunk = os.read(0, 1 << 16)
            if not chunk:
                break  # the parent is gone: finish what we have
            stream.feed(chunk)
            for item in items:
                if _dispatch(rec, item):
                    closing = True
                    break
    finally:
        rec.close()
        _report({"closed": True, **_counters(rec)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
