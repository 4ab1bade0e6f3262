"""The ``MocapSource`` interface: latest pose per body, every sample since the last drain, drop counters.

Back-ends (NatNet, Vicon) implement ``_start()`` and ``_close()`` and feed samples through ``_publish()``
from their receive thread; everything a consumer calls is implemented once here and is thread-safe.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Self

from minitaur_hil.mocap.drops import DropReason
from minitaur_hil.mocap.sample import MocapSample

Clock = Callable[[], float]

DEFAULT_QUEUE_SIZE = 4096


class MocapSource(ABC):
    """A stream of :class:`MocapSample` from one mocap system.

    :param queue_size: how many samples :meth:`drain` can hold; beyond that the oldest are dropped and
        counted under ``queue_overflow``.
    :param clock: the local clock that stamps ``t_receive`` (seconds); ``time.monotonic`` by default, so
        samples line up with the control loop's timestamps on the same host.
    """

    def __init__(self, *, queue_size: int = DEFAULT_QUEUE_SIZE, clock: Clock = time.monotonic) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self._clock = clock
        self._lock = threading.Lock()
        self._new_sample = threading.Condition(self._lock)
        self._queue: deque[MocapSample] = deque()
        self._queue_size = queue_size
        self._latest_by_id: dict[int, MocapSample] = {}
        self._latest_by_name: dict[str, MocapSample] = {}
        self._drops: Counter[str] = Counter()
        self._counters: Counter[str] = Counter()
        self._published = 0
        self._started = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Open sockets and start receiving. Calling it again is a no-op.

        :raises RuntimeError: after :meth:`close`.
        :raises OSError: when a socket cannot be opened or bound.
        """
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        if self._started:
            return
        self._start()
        self._started = True

    def close(self) -> None:
        """Stop receiving and release the sockets. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        if self._started:
            self._close()
        with self._new_sample:
            self._new_sample.notify_all()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- consumer API ------------------------------------------------------------------------------------

    def latest(self, body: str | int) -> MocapSample | None:
        """The newest sample of a body, by streaming id (int) or name (str); None if never seen."""
        with self._lock:
            return self._latest_unlocked(body)

    def _latest_unlocked(self, body: str | int) -> MocapSample | None:
        if isinstance(body, int):
            return self._latest_by_id.get(body)
        return self._latest_by_name.get(body)

    def bodies(self) -> dict[int, MocapSample]:
        """The newest sample of every body seen so far, by id."""
        with self._lock:
            return dict(self._latest_by_id)

    def drain(self) -> list[MocapSample]:
        """Every sample received since the previous drain, oldest first (at most ``queue_size``)."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out

    def wait_for_sample(self, timeout: float) -> bool:
        """Block until :meth:`drain` has something to return; False on timeout or close.

        Returns at once when samples are already waiting, so "send, then wait" cannot miss a fast reply.
        """
        deadline = time.monotonic() + timeout
        with self._new_sample:
            while not self._queue and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._new_sample.wait(remaining)
            return bool(self._queue)

    def wait_for_body(self, body: str | int, timeout: float) -> bool:
        """Block until :meth:`latest` has a sample of ``body``; False on timeout or close.

        Not the same as :meth:`wait_for_sample`: a NatNet client receives frames before the server's model
        definitions name their bodies, so the first samples may not yet be the body asked for by name.
        """
        deadline = time.monotonic() + timeout
        with self._new_sample:
            while self._latest_unlocked(body) is None and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._new_sample.wait(remaining)
            return self._latest_unlocked(body) is not None

    @property
    def drops(self) -> dict[str, int]:
        """Dropped input counted by reason (keys are :class:`DropReason` values; absent = 0)."""
        with self._lock:
            return dict(self._drops)

    @property
    def counters(self) -> dict[str, int]:
        """Other event counters: datagrams, frames, samples, frame gaps, version mismatches, …"""
        with self._lock:
            out = dict(self._counters)
            out["samples"] = self._published
            return out

    # -- back-end hooks ----------------------------------------------------------------------------------

    @abstractmethod
    def _start(self) -> None:
        """Open sockets and start the receive thread."""

    @abstractmethod
    def _close(self) -> None:
        """Stop the receive thread and close the sockets."""

    def _now(self) -> float:
        return self._clock()

    def _publish(self, samples: Iterable[MocapSample]) -> None:
        with self._new_sample:
            queue = self._queue
            for sample in samples:
                if len(queue) >= self._queue_size:
                    queue.popleft()
                    self._drops[DropReason.QUEUE_OVERFLOW.value] += 1
                queue.append(sample)
                self._latest_by_id[sample.body_id] = sample
                if sample.name:
                    self._latest_by_name[sample.name] = sample
                self._published += 1
            self._new_sample.notify_all()

    def _drop(self, reason: DropReason, n: int = 1) -> None:
        with self._lock:
            self._drops[reason.value] += n

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n
