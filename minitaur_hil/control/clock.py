"""Loop clocks: what paces the control loop and what a step's timestamp is.

* :class:`RealTimeClock` — the robot and the real-time emulator. Ticks at ``t0 + k·period`` on the monotonic
  clock (``time.monotonic``, the clock the mocap and CAN drivers stamp with); it sleeps to just before the
  deadline and spins the rest, because ``time.sleep`` alone overshoots by 50–100 µs. A tick found already late by
  a whole period is re-anchored (counted in ``missed``) instead of bursting to catch up: a burst of commands would
  be a jolt on a real robot.
* :class:`SimClock` — lockstep and free-running emulation. Never waits; the emulator advances physics when the
  bus cycle delivers a full set of commands, so the loop runs as fast as it can. A step's timestamp is sim time
  from ``time_source`` (e.g. the IMU sample time, which the emulator sets to sim time) or, without one, ``k·period``.

Both report ``now()`` in seconds; ages of sensor samples are computed against :meth:`LoopClock.monotonic`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["LoopClock", "RealTimeClock", "SimClock", "request_realtime_priority"]


def request_realtime_priority(priority: int) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority`` (1..99) so that other processes cannot delay its
    ticks; threads it starts later inherit it. Linux with CAP_SYS_NICE (or root) only; returns False where that
    is not allowed and leaves the scheduling as it was. The loop sleeps most of each period, so it does not starve
    the machine; the busy-wait before a deadline is ``RealTimeClock.spin_s`` per cycle."""
    if not 1 <= priority <= 99:
        raise ValueError(f"priority must be within 1..99, got {priority}")
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        return False
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True


class LoopClock(Protocol):
    """Paces ticks of ``period_s``. ``realtime`` tells the loop whether waiting happened in wall time."""

    realtime: bool
    missed: int

    def start(self, period_s: float) -> float:
        """Begin a new schedule now; returns the time of tick 0."""
        ...

    def wait_next(self) -> tuple[float, float]:
        """Wait for the next tick. Returns (scheduled time, actual start time) on this clock."""
        ...

    def now(self) -> float: ...

    def monotonic(self) -> float:
        """Local monotonic seconds, for the age of samples stamped by the drivers (time.monotonic)."""
        ...


class RealTimeClock:
    """Fixed-rate wall-clock pacing with a final busy-wait of ``spin_s``."""

    realtime = True

    def __init__(self, spin_s: float = 0.0003) -> None:
        self.spin_s = spin_s
        self.missed = 0
        self._period = 0.02
        self._next = 0.0

    def start(self, period_s: float) -> float:
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self._period = period_s
        now = time.monotonic()
        self._next = now
        return now

    def wait_next(self) -> tuple[float, float]:
        deadline = self._next
        now = time.monotonic()
        if now - deadline > self._period:
            # Far behind (a stall): re-anchor rather than burst through the missed ticks; the lateness is still
            # reported against the original deadline, so the stall shows up as jitter.
            self.missed += int((now - deadline) / self._period)
            self._next = now + self._period
            return deadline, now
        remaining = deadline - now - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        while (now := time.monotonic()) < deadline:
            pass
        self._next = deadline + self._period
        return deadline, now

    def now(self) -> float:
        return time.monotonic()

    def monotonic(self) -> float:
        return time.monotonic()


class SimClock:
    """No waiting; time is sim time from ``time_source`` or the tick count × period."""

    realtime = False

    def __init__(self, time_source: Callable[[], float] | None = None) -> None:
        self.time_source = time_source
        self.missed = 0
        self._period = 0.02
        self._ticks = 0
        self._t0 = 0.0

    def start(self, period_s: float) -> float:
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self._period = period_s
        self._ticks = 0
        self._t0 = self.time_source() if self.time_source is not None else 0.0
        return self._t0

    def wait_next(self) -> tuple[float, float]:
        scheduled = self._t0 + self._ticks * self._period
        self._ticks += 1
        if self.time_source is None:
            return scheduled, scheduled
        return scheduled, self.time_source()

    def now(self) -> float:
        if self.time_source is not None:
            return self.time_source()
        return self._t0 + self._ticks * self._period

    def monotonic(self) -> float:
        return time.monotonic()
