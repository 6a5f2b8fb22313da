"""Fixed-rate cyclic scheduler on absolute deadlines (``next += period``), ros2_control style.

Each cycle: sleep until ``spin_ns`` before the deadline (``time.sleep`` in Python 3.11 is an absolute
CLOCK_MONOTONIC ``clock_nanosleep`` internally), then busy-wait the last stretch, so that the wake-up
jitter of the kernel is absorbed by the spin. Never spin a whole period: RT throttling would stop a
SCHED_FIFO task that does.

Overrun policy: **skip, never catch up**. When a wake-up or a long cycle is later than one whole period,
the deadlines that passed are skipped (counted in ``missed``) and the next deadline is the first one still
in the future, so a late cycle is followed by a normal one, never by a burst. The drives hold the last
set-point meanwhile.

Per-cycle lateness (wake-up minus deadline) and cost (end of work minus wake-up) go into preallocated
int64 arrays (a ring of the last ``history`` cycles); ``wait()``/``end_cycle()`` allocate nothing that
survives the call. With an injected ``SimClock`` (lockstep runs), ``sleep_until`` simply jumps to the
deadline and no spin happens.

Usage::

    s = FixedRateScheduler(2_000_000, MonotonicClock(), spin_ns=150_000)
    s.start()
    while running:
        cycle = s.wait()        # returns at the deadline; cycle numbers 0, 1, 2 ... have no gaps
        ...                     # read -> update -> write
        s.end_cycle()
    print(s.stats())
"""
from __future__ import annotations

import numpy as np

from retinject.vocab.clock import MonotonicClock


class FixedRateScheduler:
    """Cyclic scheduler. Times in integer ns of the injected clock.

    Attributes after each ``wait()``: ``cycle`` (executed cycles - 1, consecutive), ``slot`` (index of the
    period this cycle belongs to; ``slot - cycle`` periods were skipped), ``deadline_ns``,
    ``last_lateness_ns``. After ``end_cycle()``: ``last_cost_ns``. Counters: ``overruns`` (cycles whose
    work ended after the next deadline), ``missed`` (periods skipped), ``late_wakeups`` (wake-ups later
    than one period, cyclictest's count of the same thing).
    """

    def __init__(self, period_ns: int, clock=None, spin_ns: int = 150_000, history: int = 1 << 18):
        if not isinstance(period_ns, (int, np.integer)) or period_ns <= 0:
            raise ValueError(f"period_ns must be a positive integer number of ns, got {period_ns!r}")
        if spin_ns < 0 or spin_ns >= period_ns:
            raise ValueError(f"spin_ns must be in [0, period_ns), got {spin_ns!r} for period {period_ns}")
        if history < 1:
            raise ValueError("history must be >= 1")
        self.period_ns = int(period_ns)
        self.spin_ns = int(spin_ns)
        self.clock = clock if clock is not None else MonotonicClock()
        self._sim = bool(getattr(self.clock, "simulated", False))
        self.history = int(history)
        self.lateness_ns = np.zeros(self.history, np.int64)
        self.cost_ns = np.zeros(self.history, np.int64)
        self.reset()

    def reset(self) -> None:
        """Clear counters and history (outside the loop)."""
        self.cycle = -1
        self.slot = -1
        self.deadline_ns = 0
        self._next = None
        self._wake = 0
        self.last_lateness_ns = 0
        self.last_cost_ns = 0
        self.overruns = 0
        self.missed = 0
        self.late_wakeups = 0
        self.lateness_ns[:] = 0
        self.cost_ns[:] = 0

    def start(self, first_deadline_ns: int | None = None) -> int:
        """Arm the scheduler; the first deadline is one period from now unless given. Returns it."""
        t = self.clock.now_ns() + self.period_ns if first_deadline_ns is None else int(first_deadline_ns)
        self._next = t
        return t

    def wait(self) -> int:
        """Sleep (then spin) to the next deadline; returns the cycle number (0, 1, 2 ... no gaps)."""
        if self._next is None:
            self.start()
        clock = self.clock
        period = self.period_ns
        target = self._next
        now = clock.now_ns()
        if now - target >= period:  # the previous cycle ran past one or more whole periods: skip them
            m = (now - target) // period
            target += m * period
            self.missed += m
            self.slot += m
        if self._sim:
            clock.sleep_until(target)
            now = clock.now_ns()
        else:
            wake = target - self.spin_ns
            if now < wake:
                clock.sleep_until(wake)
            now = clock.now_ns()
            while now < target:
                now = clock.now_ns()
        late = now - target
        if late >= period:  # woke up later than one whole period (host pause, preemption)
            self.late_wakeups += 1
            m = late // period
            self.missed += m
            self.slot += m
            target += m * period
        self.cycle += 1
        self.slot += 1
        i = self.cycle % self.history
        self.lateness_ns[i] = late
        self.last_lateness_ns = late
        self.deadline_ns = target
        self._wake = now
        self._next = target + period
        return self.cycle

    def end_cycle(self) -> int:
        """Mark the end of this cycle's work; returns its cost (ns). Counts an overrun when it ended after
        the next deadline."""
        now = self.clock.now_ns()
        cost = now - self._wake
        self.cost_ns[self.cycle % self.history] = cost
        self.last_cost_ns = cost
        if now > self._next:
            self.overruns += 1
        return cost

    def run(self, step, n_cycles: int | None = None) -> int:
        """Call ``step(cycle, deadline_ns) -> bool`` once per period until it returns False or ``n_cycles``
        cycles ran; returns the number of cycles."""
        self.start()
        n = 0
        while n_cycles is None or n < n_cycles:
            c = self.wait()
            keep = step(c, self.deadline_ns)
            self.end_cycle()
            n += 1
            if keep is False:
                break
        return n

    # -- outside the loop --------------------------------------------------------------------------
    def recorded(self) -> tuple[np.ndarray, np.ndarray]:
        """(lateness_ns, cost_ns) of the recorded cycles in order (the last ``history`` ones). Allocates."""
        n = self.cycle + 1
        if n <= self.history:
            return self.lateness_ns[:n].copy(), self.cost_ns[:n].copy()
        i = n % self.history
        return (np.concatenate([self.lateness_ns[i:], self.lateness_ns[:i]]),
                np.concatenate([self.cost_ns[i:], self.cost_ns[:i]]))

    def stats(self) -> dict:
        """Summary in microseconds: lateness and cost p50/p99/p99.9/max, counters."""
        lat, cost = self.recorded()
        return {
            "cycles": self.cycle + 1,
            "period_us": self.period_ns / 1e3,
            "lateness_us": percentiles_us(lat),
            "cost_us": percentiles_us(cost),
            "overruns": int(self.overruns),
            "missed_periods": int(self.missed),
            "late_wakeups": int(self.late_wakeups),
        }


def percentiles_us(x_ns) -> dict:
    """p50/p99/p99.9/max of ns samples, in us (NaN-free; empty -> zeros)."""
    x = np.asarray(x_ns, dtype=np.float64)
    if x.size == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    p = np.percentile(x, [50, 99, 99.9]) / 1e3
    return {"p50": round(float(p[0]), 3), "p99": round(float(p[1]), 3), "p999": round(float(p[2]), 3),
            "max": round(float(x.max()) / 1e3, 3)}
