"""Timing statistics and the clocks (no timed assertions: values are fed in, or sim time is used)."""

from __future__ import annotations

import numpy as np

from minitaur_hil.control.clock import SimClock
from minitaur_hil.control.timing import TimingStats


def test_percentiles_and_overruns() -> None:
    stats = TimingStats(nominal_period_s=0.02, overrun_fraction=0.5)
    for i in range(100):
        stats.record(0.02, 0.0001 * (i % 10), 0.001, 0.0005 if i != 50 else 0.02)
    summary = stats.summary()
    assert summary.cycles == 100 and summary.overruns == 1 and stats.total_overruns == 1
    assert np.isclose(summary.software_p50, 0.0015)
    assert np.isclose(summary.software_max, 0.021)
    assert np.isclose(summary.jitter_p50, np.percentile([0.0001 * (i % 10) for i in range(100)], 50))
    assert set(summary.to_message()) >= {"software_p99", "jitter_p99", "bus_p99", "overruns"}


def test_ring_keeps_last_window() -> None:
    stats = TimingStats(nominal_period_s=0.01, capacity=10)
    for i in range(25):
        stats.record(0.01, 0.0, float(i), 0.0)
    assert stats.cycles == 10 and stats.total_cycles == 25
    assert sorted(stats.arrays()["bus"]) == [float(i) for i in range(15, 25)]


def test_sim_clock_uses_time_source() -> None:
    sim_time = [5.0]
    clock = SimClock(lambda: sim_time[0])
    assert clock.start(0.02) == 5.0
    scheduled, actual = clock.wait_next()
    assert scheduled == 5.0 and actual == 5.0
    sim_time[0] = 5.02
    scheduled, actual = clock.wait_next()
    assert np.isclose(scheduled, 5.02) and actual == 5.02
    free = SimClock()
    free.start(0.5)
    free.wait_next()
    free.wait_next()
    assert free.now() == 1.0


def test_realtime_clock_reanchors_after_a_stall() -> None:
    import time

    from minitaur_hil.control.clock import RealTimeClock

    clock = RealTimeClock()
    clock.start(0.001)
    clock.wait_next()
    time.sleep(0.01)  # a stall of ~10 periods
    scheduled, actual = clock.wait_next()
    assert actual - scheduled >= 0.009  # reported as lateness against the original deadline
    assert clock.missed >= 5
    next_scheduled, _ = clock.wait_next()
    assert next_scheduled > actual  # re-anchored: no burst through the missed ticks


def test_realtime_priority_range() -> None:
    import pytest

    from minitaur_hil.control.clock import request_realtime_priority

    with pytest.raises(ValueError, match=r"1\.\.99"):
        request_realtime_priority(0)
