"""The episode recorder: MCAP files written by a thread of their own, fed without ever blocking the caller.

The control loop calls :meth:`EpisodeRecorder.log` / :meth:`EpisodeRecorder.log_can`; each call appends one
tuple to a bounded deque (no lock, no encoding, no I/O: a deque append is atomic under the GIL) and returns.
When the deque is full the message is dropped and counted per channel; the loop never waits. The writer
thread encodes JSON, writes zstd chunks, flushes (and fsyncs) every ``flush_interval_s`` and at each episode
end, so a kill -9 loses at most the last ``flush_interval_s`` plus the writer's lag.

Files: one per ``episodes_per_file`` episodes, ``episodes/NNNNNN.mcap`` named by the first episode's index,
written as ``NNNNNN.mcap.part`` and renamed when finished. Each file carries the attachments (DBC,
calibration, config) and the run metadata. A full file stays open for ``finish_linger_s`` after its last
episode's end (or until the next episode starts, or :meth:`close`): the loop hands step records over through
its own queue, so the last steps, the safe stop's events and late CAN frames can arrive after ``end_episode``
and still land in that episode's file. Messages later than that are kept and written into the next file; at
:meth:`close` with no next episode they go into ``NNNNNN-post.mcap``.
"""

from __future__ import annotations

import atexit
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from minitaur_hil.logs import channels
from minitaur_hil.logs.codec import can_frame_message, encode_message
from minitaur_hil.logs.mcap_file import LogFileWriter, free_log_path
from minitaur_hil.logs.queue_front import QueueFront
from minitaur_hil.logs.recorder_api import Recorder, RecorderStats, open_recorder

log = logging.getLogger(__name__)

# Reasons a message can be lost, besides a full queue on a named channel.
DROP_BETWEEN = "<between-episodes overflow>"
DROP_WRITER_ERROR = "<writer error>"

_Item = tuple[Any, ...]

__all__ = ["EpisodeRecorder", "Recorder", "RecorderStats", "open_recorder"]


class EpisodeRecorder(QueueFront):
    """Record episodes to MCAP from a writer thread; see the module docstring.

    :param episodes_dir: the run's ``episodes/`` folder (created if missing).
    :param attachments: files attached to every log, by name (``mit_motor.dbc``, ``calibration.toml``,
        ``config.toml``), as bytes.
    :param metadata: run metadata stored in every file (config hash, git hash, robot name, ...).
    :param episodes_per_file: episodes per file (1 = one file per episode).
    :param max_queue: bound of the message queue; beyond it messages are dropped and counted.
    :param flush_interval_s: the writer finishes its chunk and fsyncs at least this often while data arrive.
    :param chunk_size: bytes of uncompressed messages per zstd chunk (smaller = smaller compression stalls).
    :param fsync: fsync on every flush (off only for throwaway logs).
    :param on_file_complete: called in the writer thread with the final path of each finished file.
    :param recover_leftovers: salvage ``*.mcap.part`` files left in ``episodes_dir`` by a crash, first.
    :param finish_linger_s: how long a full file stays open after its last episode ended, for the
        messages still on their way (s; 0 = finish at once).
    :param poll_s: how often an idle writer looks at the queue (log() does not wake it: that would cost the
        caller a lock). Short polls keep each burst of work, and so each GIL hold, small.
    :param gil_slice_s: the writer releases the GIL after at most this much work in a row, so that the
        control thread never waits longer for it (see ``scripts/bench_recorder.py``).
    """

    def __init__(
        self,
        episodes_dir: Path | str,
        attachments: Mapping[str, bytes] | None = None,
        metadata: Mapping[str, str] | None = None,
        *,
        episodes_per_file: int = 1,
        max_queue: int = 100_000,
        max_between_episodes: int = 20_000,
        flush_interval_s: float = 0.5,
        chunk_size: int = 256 * 1024,
        fsync: bool = True,
        on_file_complete: Callable[[Path], None] | None = None,
        recover_leftovers: bool = True,
        gil_slice_s: float = 0.0005,
        poll_s: float = 0.002,
        finish_linger_s: float = 1.0,
    ) -> None:
        if episodes_per_file < 1:
            raise ValueError(f"episodes_per_file must be >= 1, got {episodes_per_file}")
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        if not 0.0 < flush_interval_s <= 1.0:
            raise ValueError(f"flush_interval_s must be in (0, 1] s, got {flush_interval_s}")
        self.episodes_dir = Path(episodes_dir)
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        self.recovered: list[Path] = []
        if recover_leftovers:
            from minitaur_hil.logs.recover import recover_leftovers as _recover

            self.recovered = [report.output for report in _recover(self.episodes_dir) if report.output]
        self._attachments = {str(k): bytes(v) for k, v in (attachments or {}).items()}
        self._metadata = {str(k): str(v) for k, v in (metadata or {}).items()}
        self._episodes_per_file = episodes_per_file
        self._max_queue = max_queue
        self._max_between = max_between_episodes
        self._flush_interval_s = flush_interval_s
        self._chunk_size = chunk_size
        self._fsync = fsync
        self._on_file_complete = on_file_complete
        self._gil_slice_s = gil_slice_s
        self._poll_s = poll_s
        self._finish_linger_s = finish_linger_s
        self._finish_due: float | None = None  # monotonic time at which the full, open file is finished

        self._queue: deque[_Item] = deque()
        self._wake = threading.Event()
        self._drop_lock = threading.Lock()
        self._drops: dict[str, int] = {}
        self._accepted = 0
        self._closed = False

        # Writer-thread state.
        self._file: LogFileWriter | None = None
        self._file_episodes: list[int] = []
        self._episode: int | None = None
        self._episode_drops_at_start = 0
        self._file_drops_at_open = 0
        self._last_index: int | None = None
        self._between: list[_Item] = []
        self._last_flush = time.monotonic()
        self._written = 0
        self._high_water = 0
        self._completed: list[Path] = []
        self._error: str | None = None

        self._thread = threading.Thread(target=self._run, name="episode-recorder", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # ---- caller side: never blocks -------------------------------------------------------------------

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Block until everything queued so far is on disk. For tests and between episodes, not the loop."""
        done = threading.Event()
        self._control(("f", done))
        return done.wait(timeout)

    def close(self, timeout: float | None = 30.0) -> None:
        """Write what is queued, finish the open file, stop the thread. Idempotent."""
        if self._closed:
            return
        self._control(("x",))
        self._closed = True
        atexit.unregister(self.close)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("episode recorder did not finish within %s s; its .part file is recoverable", timeout)

    def _written_count(self) -> int:
        return self._written

    def _control(self, item: _Item) -> None:
        if self._closed:
            if item[0] == "f":
                item[1].set()
            return
        self._queue.append(item)  # control items are never dropped
        self._wake.set()

    # ---- writer thread -------------------------------------------------------------------------------

    def _run(self) -> None:
        queue = self._queue
        clock = time.perf_counter
        slice_start = clock()
        while True:
            try:
                item = queue.popleft()
            except IndexError:
                self._maybe_flush()
                wait = min(
                    self._poll_s, max(0.0, self._flush_interval_s - (time.monotonic() - self._last_flush))
                )
                self._wake.wait(wait)
                self._wake.clear()
                slice_start = clock()
                continue
            self._high_water = max(self._high_water, len(queue) + 1)
            try:
                if self._handle(item):
                    return
            except Exception as exc:  # noqa: BLE001 -- a disk error must not kill the thread: count and carry on
                self._writer_error(exc)
            self._maybe_flush()
            if clock() - slice_start > self._gil_slice_s:
                # Encoding holds the GIL; a thread waiting for it (the control loop, back from a CAN
                # reply) would otherwise wait for the interpreter's switch interval (5 ms by default).
                # Sleeping releases it now, so the wait is bounded by one slice.
                time.sleep(0)
                slice_start = clock()

    def _handle(self, item: _Item) -> bool:
        """Process one queued item; True when the recorder is closing."""
        kind = item[0]
        if kind == "m" or kind == "c":
            self._write_or_hold(item)
        elif kind == "s":
            self._start(item[1], item[2])
        elif kind == "e":
            self._end(item[1], item[2])
        elif kind == "f":
            if self._file is not None and self._file.dirty:
                self._flush_now()
            item[1].set()
        elif kind == "x":
            self._close_files()
            return True
        return False

    def _write_or_hold(self, item: _Item) -> None:
        if self._file is None:
            if len(self._between) < self._max_between:
                self._between.append(item)
            else:
                self._drop(DROP_BETWEEN)
            return
        self._write(self._file, item)

    def _write(self, file: LogFileWriter, item: _Item) -> None:
        if item[0] == "m":
            _, topic, t_ns, message = item
            file.add(topic, t_ns, encode_message(message, t_ns))
        else:
            _, t_ns, arbitration_id, data, is_extended, is_rx = item
            file.add(channels.CAN, t_ns, can_frame_message(t_ns, arbitration_id, data, is_extended, is_rx))
        self._written += 1

    def _open(self, stem: str) -> LogFileWriter:
        path = free_log_path(self.episodes_dir, stem)
        file = LogFileWriter(
            path,
            attachments=self._attachments,
            metadata=self._metadata,
            chunk_size=self._chunk_size,
            fsync=self._fsync,
        )
        self._file = file
        self._file_episodes = []
        self._file_drops_at_open = self.drops
        held, self._between = self._between, []
        for item in held:
            self._write(file, item)
        self._last_flush = time.monotonic()
        return file

    def _start(self, index: int, t_ns: int) -> None:
        if self._episode is not None:
            log.warning("episode %d started before episode %d ended; ending it", index, self._episode)
            self._end({"end_reason": "not ended (next episode started)"}, t_ns)
        if self._finish_due is not None:  # the previous file is full and lingering: finish it now
            self._finish_file()
        file = self._file if self._file is not None else self._open(f"{index:06d}")
        self._episode = index
        self._last_index = index
        self._file_episodes.append(index)
        self._episode_drops_at_start = self.drops
        file.add(channels.EPISODE, t_ns, encode_message({"episode": index, "event": "start"}, t_ns))

    def _end(self, summary: dict[str, Any], t_ns: int) -> None:
        file = self._file
        if self._episode is None or file is None:
            log.warning("end_episode without a started episode; summary kept as a between-episode message")
            self._write_or_hold(
                ("m", channels.EPISODE, t_ns, {"episode": -1, "event": "end", "summary": summary})
            )
            return
        index = self._episode
        summary = {**summary, "recorder_drops": self.drops - self._episode_drops_at_start}
        file.add(
            channels.EPISODE,
            t_ns,
            encode_message({"episode": index, "event": "end", "summary": summary}, t_ns),
        )
        file.add_metadata(f"episode/{index:06d}", summary)
        self._episode = None
        self._flush_now()
        if len(self._file_episodes) >= self._episodes_per_file:
            self._finish_due = time.monotonic() + self._finish_linger_s
            if self._finish_linger_s <= 0:
                self._finish_file()

    def _finish_file(self) -> None:
        file = self._file
        if file is None:
            return
        file.add_metadata(
            "recorder",
            {
                "episodes": self._file_episodes,
                "messages": file.message_count,
                "drops": self.drops - self._file_drops_at_open,
                "drops_by_channel": self.drops_by_channel,
                "queue_high_water": self._high_water,
            },
        )
        self._file = None
        self._finish_due = None
        path = file.finish()
        self._completed.append(path)
        if self._on_file_complete is not None:
            try:
                self._on_file_complete(path)
            except Exception:
                log.exception("on_file_complete callback failed for %s", path)

    def _close_files(self) -> None:
        if self._episode is not None:
            self._end({"end_reason": "recorder closed"}, time.time_ns())
        if self._file is not None:
            self._finish_file()
        if self._between:  # messages after the last episode: keep them in a file of their own
            last = -1 if self._last_index is None else self._last_index
            self._open(f"{last:06d}-post")
            self._finish_file()

    def _flush_now(self) -> None:
        if self._file is not None:
            self._file.flush()
        self._last_flush = time.monotonic()

    def _maybe_flush(self) -> None:
        if self._finish_due is not None and time.monotonic() >= self._finish_due:
            self._finish_file()
        if time.monotonic() - self._last_flush < self._flush_interval_s:
            return
        if self._file is not None and self._file.dirty:
            self._file.flush()
        self._last_flush = time.monotonic()

    def _writer_error(self, exc: Exception) -> None:
        self._error = f"{type(exc).__name__}: {exc}"
        self._drop(DROP_WRITER_ERROR)
        log.error("episode recorder write failed: %s", self._error)
        file = self._file
        if file is not None:
            try:
                file.flush()
            except Exception:  # noqa: BLE001 -- the file is broken: abandon it, the .part stays for log recover
                self._file = None
                try:
                    file.abandon()
                except OSError:
                    pass
