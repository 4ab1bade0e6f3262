"""Live statistics over a :class:`MocapSource`'s samples, for ``mocap status``: rate, latency, last pose."""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

from minitaur_hil.mocap.sample import MocapSample


@dataclass
class BodyStats:
    """Recent history of one body (the last ``window`` samples)."""

    last: MocapSample
    receive_times: deque[float] = field(default_factory=lambda: deque(maxlen=240))
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=240))
    tracked: deque[bool] = field(default_factory=lambda: deque(maxlen=240))
    count: int = 0

    @property
    def rate_hz(self) -> float | None:
        """Sample rate over the window, from receive times."""
        if len(self.receive_times) < 2:
            return None
        span = self.receive_times[-1] - self.receive_times[0]
        return (len(self.receive_times) - 1) / span if span > 0 else None

    @property
    def latency_median(self) -> float | None:
        return statistics.median(self.latencies) if self.latencies else None

    @property
    def tracked_fraction(self) -> float:
        return sum(self.tracked) / len(self.tracked) if self.tracked else 0.0


class SourceMonitor:
    """Feed it every drained batch; it keeps per-body statistics."""

    def __init__(self) -> None:
        self.bodies: dict[int, BodyStats] = {}
        self.samples = 0

    def update(self, samples: list[MocapSample]) -> None:
        for sample in samples:
            stats = self.bodies.get(sample.body_id)
            if stats is None:
                stats = self.bodies[sample.body_id] = BodyStats(sample)
            stats.last = sample
            stats.count += 1
            stats.receive_times.append(sample.t_receive)
            stats.tracked.append(sample.tracked)
            if sample.latency is not None:
                stats.latencies.append(sample.latency)
        self.samples += len(samples)
