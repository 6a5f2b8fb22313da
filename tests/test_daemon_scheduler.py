"""Fixed-rate scheduler: deadlines, skip-on-overrun policy, lockstep with SimClock, no allocation."""
from __future__ import annotations

import sys
import time
import tracemalloc

import numpy as np
import pytest

from retinject.vocab.clock import MonotonicClock, SimClock
from retinject.rt.daemon.scheduler import FixedRateScheduler, percentiles_us

P = 2_000_000  # 2 ms


def test_lockstep_simclock_exact_grid():
    clk = SimClock(1_000)
    s = FixedRateScheduler(P, clk, spin_ns=0)
    deadlines = []
    n = s.run(lambda c, d: deadlines.append((c, d, clk.now_ns())), n_cycles=1000)
    assert n == 1000
    c, d, now = map(np.array, zip(*deadlines))
    assert np.array_equal(c, np.arange(1000))
    assert np.array_equal(d, 1_000 + P * (np.arange(1000) + 1))
    assert np.array_equal(now, d)  # the clock jumped to each deadline
    st = s.stats()
    assert st["lateness_us"]["max"] == 0 and st["overruns"] == 0 and st["missed_periods"] == 0


def test_overrun_skips_missed_periods_never_bursts():
    clk = SimClock(0)
    s = FixedRateScheduler(P, clk, spin_ns=0)
    seen = []

    def step(c, d):
        seen.append(d)
        if c == 10:
            clk.advance(int(2.5 * P))  # this cycle's work takes 2.5 periods

    s.run(step, n_cycles=20)
    d = np.diff(np.array(seen))
    assert np.all(d >= P), "catch-up burst: two deadlines closer than one period"
    assert np.all(np.array(seen) % P == 0), "deadlines left the grid"
    # work ended at 13.5 P: the deadline at 12 P is skipped, the one at 13 P runs (late)
    assert s.overruns == 1 and s.missed == 1
    assert s.slot - s.cycle == 1
    # the cycle after the overrun runs at the newest passed deadline, late by half a period
    lat, _ = s.recorded()
    assert lat[11] == P // 2 and lat[12] == 0


def test_late_wakeup_counts_like_cyclictest():
    class PausingClock(SimClock):
        """Simulates a host pausing the vCPU: one sleep overshoots by 3.2 periods."""

        n = 0

        def sleep_until(self, t):
            super().sleep_until(t)
            self.n += 1
            if self.n == 5:
                self.advance(int(3.2 * P))

    s = FixedRateScheduler(P, PausingClock(0), spin_ns=0)
    s.run(lambda c, d: None, n_cycles=10)
    lat, _ = s.recorded()
    assert s.late_wakeups == 1 and s.missed == 3
    assert lat[4] == int(3.2 * P)  # raw lateness against the intended deadline is recorded
    assert s.cycle == 9 and s.slot == 12


def test_real_clock_generous_bounds():
    s = FixedRateScheduler(P, MonotonicClock(), spin_ns=200_000)
    t0 = time.monotonic_ns()
    s.run(lambda c, d: None, n_cycles=250)
    wall = (time.monotonic_ns() - t0) / 1e9
    st = s.stats()
    assert 0.45 <= wall <= 2.0, wall  # 250 periods of 2 ms (+ skipped ones on a loaded box)
    assert st["lateness_us"]["p50"] < 1000, st  # generous: a loaded 2-core VM
    assert st["cycles"] == 250 and st["cost_us"]["max"] >= 0
    assert (s.deadline_ns - s._next + P) == 0


def test_no_allocation_in_the_loop():
    s = FixedRateScheduler(P, SimClock(0), spin_ns=0, history=1024)
    s.start()
    for _ in range(200):  # warm up
        s.wait()
        s.end_cycle()
    # tracemalloc counts every thread of the process: threads that earlier tests left running (bus readers,
    # log pumps) must not allocate into this measurement, so no other thread gets the GIL while it runs (the
    # simulated clock never blocks, so this thread never gives it up)
    interval = sys.getswitchinterval()
    tracemalloc.start()
    sys.setswitchinterval(100.0)
    try:
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(20000):
            s.wait()
            s.end_cycle()
        cur, peak = tracemalloc.get_traced_memory()
    finally:
        sys.setswitchinterval(interval)
        tracemalloc.stop()
    assert cur - base < 512, f"memory grew by {cur - base} B over 20000 cycles"
    assert peak - base < 2048, f"transient allocations peaked at {peak - base} B"


def test_no_allocation_real_clock():
    s = FixedRateScheduler(1_000_000, MonotonicClock(), spin_ns=100_000, history=4096)
    s.start()
    for _ in range(50):
        s.wait()
        s.end_cycle()
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(300):
            s.wait()
            s.end_cycle()
        cur, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert cur - base < 512, f"memory grew by {cur - base} B"


def test_history_ring_wraps():
    s = FixedRateScheduler(P, SimClock(0), spin_ns=0, history=8)
    s.run(lambda c, d: None, n_cycles=20)
    lat, cost = s.recorded()
    assert lat.shape == (8,) and cost.shape == (8,)


def test_bad_arguments():
    with pytest.raises(ValueError, match="period_ns"):
        FixedRateScheduler(0)
    with pytest.raises(ValueError, match="period_ns"):
        FixedRateScheduler(2.5e6)
    with pytest.raises(ValueError, match="spin_ns"):
        FixedRateScheduler(P, spin_ns=P)
    assert percentiles_us([])["max"] == 0.0
    assert percentiles_us([1000, 2000, 3000])["p50"] == 2.0
