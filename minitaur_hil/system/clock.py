"""The common clock. Every record carries seconds on one shared time line:

* on hardware and in real-time emulation, the wall clock (kept in step between hosts by chrony or PTP),
  reached from this process's monotonic stamps by one offset measured at start, so a wall-clock step while
  running cannot tear an episode's timeline;
* in lockstep emulation, sim time, which the emulator writes into the IMU sample times and the NatNet
  timestamps, so nothing else needs a special case.
"""

from __future__ import annotations

import time

_MONO_TO_WALL = time.time() - time.monotonic()


def monotonic_to_common(t_monotonic: float) -> float:
    """This process's monotonic seconds on the shared wall-clock line."""
    return t_monotonic + _MONO_TO_WALL


def now_common() -> float:
    return monotonic_to_common(time.monotonic())
