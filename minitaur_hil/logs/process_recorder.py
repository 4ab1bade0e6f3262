"""An :class:`EpisodeRecorder` whose encoding, compression and disk writes run in a separate process.

The caller's side is the same as the thread recorder's (``log()`` is a bounded deque append that never
blocks, drops are counted), but the only work left in the caller's process is a feeder thread that packs each
item with msgpack (about 0.5 µs for a CAN frame, a few µs for a message of float lists) and writes batches to
the writer process's stdin. JSON encoding, MCAP records, zstd and fsync no longer compete with the control
loop for the GIL, and a backlog after a slow disk is worked off in the other process.

A kill -9 of the caller closes the pipe; the writer process then finishes its files normally, so only what
was still in the caller's queue is lost. A dead writer process is reported (``stats.error``) and everything
logged afterwards is dropped and counted.
"""

from __future__ import annotations

import atexit
import itertools
import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from minitaur_hil.logs import channels
from minitaur_hil.logs.queue_front import QueueFront
from minitaur_hil.msgpack_arrays import packb

log = logging.getLogger(__name__)

DROP_WRITER_GONE = "<writer process gone>"
_BATCH_BYTES = 64 * 1024


class ProcessEpisodeRecorder(QueueFront):
    """The :class:`~minitaur_hil.logs.recorder.EpisodeRecorder` API with the writer in its own process.

    Takes the same parameters (they are passed on to the recorder in the writer process); ``poll_s`` and
    ``gil_slice_s`` apply to the feeder thread here, ``start_timeout_s`` bounds the writer process's start.
    """

    def __init__(
        self,
        episodes_dir: Path | str,
        attachments: Mapping[str, bytes] | None = None,
        metadata: Mapping[str, str] | None = None,
        *,
        max_queue: int = 100_000,
        on_file_complete: Callable[[Path], None] | None = None,
        poll_s: float = 0.002,
        gil_slice_s: float = 0.0005,
        start_timeout_s: float = 30.0,
        **recorder_settings: Any,
    ) -> None:
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        self.episodes_dir = Path(episodes_dir)
        self._max_queue = max_queue
        self._poll_s = poll_s
        self._gil_slice_s = gil_slice_s
        self._on_file_complete = on_file_complete
        self._queue: deque[tuple[Any, ...]] = deque()
        self._wake = threading.Event()
        self._drop_lock = threading.Lock()
        self._drops: dict[str, int] = {}
        self._child_drops: dict[str, int] = {}
        self._accepted = 0
        self._written = 0  # shipped to the writer process
        self._child_written = 0  # written to the file, as the writer process last reported
        self._high_water = 0
        self._closed = False
        self._error: str | None = None
        self._completed: list[Path] = []
        self._acks: dict[int, threading.Event] = {}
        self._tokens = itertools.count(1)
        self._ready = threading.Event()
        self._exited = threading.Event()
        self.recovered: list[Path] = []

        env = dict(os.environ)
        package_root = str(Path(__file__).resolve().parent.parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "minitaur_hil.logs.writer_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            start_new_session=True,  # Ctrl-C reaches the caller, which then closes the log in order
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._stdin_fd = self._proc.stdin.fileno()
        config = {
            "episodes_dir": str(self.episodes_dir),
            "attachments": {str(k): bytes(v) for k, v in (attachments or {}).items()},
            "metadata": {str(k): str(v) for k, v in (metadata or {}).items()},
            "max_queue": max_queue,
            **recorder_settings,
        }
        self._reader = threading.Thread(
            target=self._read_reports, name="episode-recorder-reports", daemon=True
        )
        self._reader.start()
        self._write_all(packb(["config", config]))
        if not self._ready.wait(start_timeout_s) or self._exited.is_set():
            self._proc.kill()
            self._proc.wait()
            raise RuntimeError(
                f"the log writer process did not start within {start_timeout_s} s "
                f"(exit code {self._proc.poll()}); see its messages above"
            )
        self._feeder = threading.Thread(target=self._feed, name="episode-recorder-feeder", daemon=True)
        self._feeder.start()
        atexit.register(self.close)

    # ---- caller side: never blocks (same contract as EpisodeRecorder) ---------------------------------

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Block until everything queued so far is on disk in the writer process."""
        if self._closed:
            return True
        if self._exited.is_set():
            return False
        token = next(self._tokens)
        done = threading.Event()
        self._acks[token] = done
        self._control(("f", token))
        ok = done.wait(timeout)
        self._acks.pop(token, None)
        return ok and not self._exited.is_set() and self._error is None

    def close(self, timeout: float | None = 30.0) -> None:
        """Send what is queued, let the writer process finish its files and exit. Idempotent."""
        if self._closed:
            return
        self._control(("x",))
        self._closed = True
        atexit.unregister(self.close)
        self._feeder.join(timeout)
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error(
                "log writer process did not exit within %s s; killing it (its .part is recoverable)", timeout
            )
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout)

    def _written_count(self) -> int:
        return self._child_written

    def _writer_drops(self) -> dict[str, int]:
        return dict(self._child_drops)

    @property
    def writer_pid(self) -> int:
        return self._proc.pid

    def _control(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            if item[0] == "f":
                self._acks.get(item[1], threading.Event()).set()
            return
        self._queue.append(item)
        self._wake.set()

    # ---- feeder thread: pack and ship -----------------------------------------------------------------

    def _feed(self) -> None:
        queue = self._queue
        batch = bytearray()
        in_batch = 0  # data items packed into ``batch``: lost, and counted, if the write fails
        tokens: list[int] = []  # flush tokens in ``batch``: released if the write fails
        gone = False
        clock = time.perf_counter
        slice_start = clock()
        while True:
            closing = False
            while len(batch) < _BATCH_BYTES:
                if clock() - slice_start > self._gil_slice_s:
                    time.sleep(0)  # packing holds the GIL: let a waiting control thread have it
                    slice_start = clock()
                try:
                    item = queue.popleft()
                except IndexError:
                    break
                self._high_water = max(self._high_water, len(queue) + 1)
                kind = item[0]
                if gone:
                    if kind in ("m", "c"):
                        self._drop(DROP_WRITER_GONE)
                    elif kind == "f":
                        self._release(item[1])
                    closing = closing or kind == "x"
                    continue
                try:
                    batch += packb(item)
                except (TypeError, ValueError) as exc:  # an unloggable value: that message only
                    self._error = f"cannot pack a {item[1]!r} message: {exc}"
                    self._drop(str(item[1]) if kind == "m" else channels.CAN)
                    continue
                if kind in ("m", "c"):
                    in_batch += 1
                elif kind == "f":
                    tokens.append(item[1])
                elif kind == "x":
                    closing = True
                    break
            if batch and not gone:
                if self._write_all(bytes(batch)):
                    self._written += in_batch
                else:
                    gone = True
                    if in_batch:
                        self._drop(DROP_WRITER_GONE, in_batch)
                    for token in tokens:
                        self._release(token)
            batch.clear()
            in_batch = 0
            tokens.clear()
            if closing:
                if self._proc.stdin is not None:
                    try:
                        self._proc.stdin.close()
                    except OSError:
                        pass
                return
            if not queue:
                self._wake.wait(self._poll_s)
                self._wake.clear()
                slice_start = clock()

    def _release(self, token: int) -> None:
        event = self._acks.get(token)
        if event is not None:
            event.set()

    def _write_all(self, data: bytes) -> bool:
        """Write ``data`` to the writer process (the feeder may block here; the caller never does)."""
        view = memoryview(data)
        try:
            while view:
                written = os.write(self._stdin_fd, view)
                view = view[written:]
        except OSError as exc:  # BrokenPipe: the writer process died
            self._error = f"log writer process gone: {exc} (exit code {self._proc.poll()})"
            log.error(self._error)
            return False
        return True

    # ---- reader thread: the writer process's reports --------------------------------------------------

    def _read_reports(self) -> None:
        assert self._proc.stdout is not None
        for raw in self._proc.stdout:
            try:
                report = json.loads(raw)
            except ValueError:
                continue
            if "drops_by_channel" in report:
                self._child_drops = {str(k): int(v) for k, v in report["drops_by_channel"].items()}
                self._child_written = int(report.get("written", 0))
            if report.get("error"):
                self._error = str(report["error"])
            if "ready" in report:
                self.recovered = [Path(p) for p in report.get("recovered", [])]
                self._ready.set()
            if "file" in report:
                path = Path(report["file"])
                self._completed.append(path)
                if self._on_file_complete is not None:
                    try:
                        self._on_file_complete(path)
                    except Exception:
                        log.exception("on_file_complete callback failed for %s", path)
            if "ack" in report:
                event = self._acks.get(int(report["ack"]))
                if event is not None:
                    event.set()
        self._exited.set()
        self._ready.set()  # a writer that died at start-up must not leave the constructor waiting
        for event in list(self._acks.values()):
            event.set()
