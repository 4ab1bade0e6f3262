"""Sensor and PD latency: ring buffers of per-sim-step readings, read back a fraction of a step apart.

The world keeps one entry per sim step (newest at the write index); a delay of ``d`` seconds is ``k`` whole
steps plus a fraction ``f``, and the delayed value is the linear interpolation between the entries ``k`` and
``k + 1`` steps back, as in the sim-to-real Minitaur env (``docs/reference/minitaur_sim.md`` §7).
"""

from __future__ import annotations

#: Ring length in sim steps (127 ms of history at 1 kHz).
HISTORY = 128


def delay_in_steps(delay_s: float, sim_dt_s: float, history: int = HISTORY) -> tuple[int, float]:
    """(whole steps, fraction of a step) for a delay; raises ValueError beyond the ring."""
    limit = (history - 2) * sim_dt_s
    if not 0.0 <= delay_s <= limit:
        raise ValueError(f"latency {delay_s} s must be within 0..{limit:.3f} s")
    exact = delay_s / sim_dt_s
    if abs(exact - round(exact)) < 1e-9:  # 0.003 / 0.001 is 2.9999999999999996 in floating point
        return round(exact), 0.0
    steps = int(exact)
    return steps, exact - steps


def interpolate(ring: list[list[float]], index: int, frac: float) -> list[float]:
    """``ring[index]`` moved ``frac`` of the way to the entry before it (older)."""
    a = ring[index % len(ring)]
    if frac == 0.0:
        return a
    b = ring[(index - 1) % len(ring)]
    return [x + frac * (y - x) for x, y in zip(a, b, strict=True)]
