"""Mocap server clock -> local clock, from NatNet echo requests (Cristian's algorithm, docs/reference/natnet.md §8).

Each echo gives (t0 local send, server ticks at receipt, t2 local receive). The server read its clock
somewhere in [t0, t2]; assuming the middle, offset = ticks/f − (t0 + t2)/2 with an error of at most
RTT/2. The estimate keeps the offset of the minimum-RTT echo among the recent ones, because queueing only
ever lengthens a round trip, so the shortest one bounds the error most tightly.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EchoSample:
    t_send: float  # local clock, s
    t_receive: float  # local clock, s
    server_time: float  # server ticks / frequency, s

    @property
    def rtt(self) -> float:
        return self.t_receive - self.t_send

    @property
    def offset(self) -> float:
        """server time − local time at the moment the server stamped the echo."""
        return self.server_time - 0.5 * (self.t_send + self.t_receive)


class EchoClockOffset:
    """Running estimate of ``server_time − local_time`` in seconds from echo round trips.

    :param window: how many recent echoes to keep; the minimum-RTT one among them gives the estimate, so
        a window of a minute at 1 Hz follows slow drift while rejecting queueing delays.
    :param max_rtt_s: echoes with a longer round trip (or a negative one) are ignored.
    """

    def __init__(self, window: int = 64, max_rtt_s: float = 0.5) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self._samples: deque[EchoSample] = deque(maxlen=window)
        self._max_rtt_s = max_rtt_s
        self._lock = threading.Lock()
        self._best: EchoSample | None = None

    def add(self, t_send: float, t_receive: float, server_ticks: int, frequency: float) -> bool:
        """Add one echo; False (and ignored) when the round trip is implausible or frequency is not > 0."""
        if frequency <= 0:
            return False
        sample = EchoSample(t_send, t_receive, server_ticks / frequency)
        if not 0.0 <= sample.rtt <= self._max_rtt_s:
            return False
        with self._lock:
            self._samples.append(sample)
            self._best = min(self._samples, key=lambda s: s.rtt)
        return True

    @property
    def offset(self) -> float | None:
        """server − local in seconds, or None before the first usable echo."""
        best = self._best
        return None if best is None else best.offset

    @property
    def rtt(self) -> float | None:
        """Round trip of the echo behind the current estimate, in seconds."""
        best = self._best
        return None if best is None else best.rtt

    @property
    def count(self) -> int:
        return len(self._samples)

    def to_local(self, server_time: float) -> float | None:
        """A server-clock time (s) on the local clock, or None before the first echo."""
        offset = self.offset
        return None if offset is None else server_time - offset
