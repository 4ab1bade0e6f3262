"""Per-cycle timing of the control loop: period, jitter, bus round trip, compute time, overruns.

One :class:`CycleTiming` per bus cycle; :class:`TimingStats` keeps the last ``capacity`` cycles in preallocated
numpy rings (no allocation per cycle) and summarises them as percentiles for the live view, the /timing log
channel and ``scripts/bench_loop.py``.

* period — time between the starts of consecutive cycles (s);
* jitter — start time minus the scheduled tick (s, ≥ 0 in real time; 0 in lockstep);
* bus — duration of ``MotorBus.cycle`` (send all commands, collect all replies) (s);
* compute — the loop's own work in the cycle: safety checks, observation, policy, leg model, record (s);
* software — bus + compute, i.e. everything but the wait;
* overrun — software time above ``overrun_fraction`` × the nominal period (real time only: in lockstep the
  emulator's physics runs inside the bus call and there is no deadline).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CycleTiming", "TimingStats", "TimingSummary"]


@dataclass(frozen=True, slots=True)
class CycleTiming:
    period_s: float
    jitter_s: float
    bus_s: float
    compute_s: float
    overrun: bool

    @property
    def software_s(self) -> float:
        return self.bus_s + self.compute_s


@dataclass(frozen=True, slots=True)
class TimingSummary:
    """Percentiles in seconds over the recorded window."""

    cycles: int
    overruns: int
    period_p50: float
    period_p99: float
    jitter_p50: float
    jitter_p99: float
    bus_p50: float
    bus_p99: float
    compute_p50: float
    compute_p99: float
    software_p50: float
    software_p99: float
    software_max: float

    def to_message(self) -> dict[str, float | int]:
        """The /timing log record (JSON-ready; times in seconds)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


class TimingStats:
    """Ring buffers of the last ``capacity`` cycles plus running totals over the whole run."""

    def __init__(
        self, nominal_period_s: float, overrun_fraction: float = 1.0, capacity: int = 100_000
    ) -> None:
        if nominal_period_s <= 0 or capacity <= 0:
            raise ValueError("nominal_period_s and capacity must be > 0")
        self.nominal_period_s = nominal_period_s
        self.overrun_limit_s = nominal_period_s * overrun_fraction
        self._data = np.zeros((4, capacity))  # period, jitter, bus, compute
        self._count = 0
        self.total_cycles = 0
        self.total_overruns = 0
        self._overruns_at_reset = 0

    def reset(self) -> None:
        """Start a new window (an episode); the run totals keep counting."""
        self._count = 0
        self._overruns_at_reset = self.total_overruns

    def record(
        self, period_s: float, jitter_s: float, bus_s: float, compute_s: float, *, can_overrun: bool = True
    ) -> CycleTiming:
        """Add one cycle. ``can_overrun`` False (lockstep: no deadline) never counts an overrun."""
        overrun = can_overrun and bus_s + compute_s > self.overrun_limit_s
        slot = self._count % self._data.shape[1]
        self._data[:, slot] = (period_s, jitter_s, bus_s, compute_s)
        self._count += 1
        self.total_cycles += 1
        self.total_overruns += int(overrun)
        return CycleTiming(period_s, jitter_s, bus_s, compute_s, overrun)

    @property
    def cycles(self) -> int:
        return min(self._count, self._data.shape[1])

    def arrays(self, last: int | None = None) -> dict[str, np.ndarray]:
        """Copies of the recorded window (or of its ``last`` cycles): period, jitter, bus, compute, software (s)."""
        n, capacity = self.cycles, self._data.shape[1]
        if last is not None and last < n:
            end = self._count % capacity
            idx = np.arange(end - last, end) % capacity
            data = self._data[:, idx].copy()
        else:
            data = self._data[:, :n].copy()
        return {
            "period": data[0],
            "jitter": data[1],
            "bus": data[2],
            "compute": data[3],
            "software": data[2] + data[3],
        }

    def summary(self, last: int | None = None) -> TimingSummary:
        """Percentiles over the window, or over its ``last`` cycles (cheap enough for a live view)."""
        arrays = self.arrays(last)
        n = arrays["bus"].size
        overruns = self.total_overruns - self._overruns_at_reset

        def pct(name: str, q: float) -> float:
            # The first period of a schedule is undefined (recorded as 0): leave it out.
            values = arrays[name][1:] if name == "period" else arrays[name]
            return float(np.percentile(values, q)) if values.size else 0.0

        return TimingSummary(
            cycles=n,
            overruns=overruns,
            period_p50=pct("period", 50),
            period_p99=pct("period", 99),
            jitter_p50=pct("jitter", 50),
            jitter_p99=pct("jitter", 99),
            bus_p50=pct("bus", 50),
            bus_p99=pct("bus", 99),
            compute_p50=pct("compute", 50),
            compute_p99=pct("compute", 99),
            software_p50=pct("software", 50),
            software_p99=pct("software", 99),
            software_max=float(arrays["software"].max()) if n else 0.0,
        )
