"""Where a training run's wall time goes: reset, collection (bus + physics + control), learner, checkpoints."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


class TimeSplit:
    def __init__(self) -> None:
        self._totals: defaultdict[str, float] = defaultdict(float)

    @contextmanager
    def measure(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._totals[name] += time.perf_counter() - t0

    def add(self, name: str, seconds: float) -> None:
        self._totals[name] += seconds

    def add_collect(self, result: Any, wall_s: float) -> None:
        self._totals["collect"] += wall_s

    def totals(self) -> dict[str, float]:
        return dict(self._totals)
