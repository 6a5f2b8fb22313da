"""Injected clocks: the loop takes 'now' from a clock object, never from time.* directly.

``MonotonicClock`` is real time (``time.monotonic_ns``); ``SimClock`` is advanced explicitly by a
lockstep runner so the same pipeline and control code run a deterministic, faster-than-real-time trial.
All times are integer nanoseconds.
"""
from __future__ import annotations

import time


class MonotonicClock:
    """Real time: CLOCK_MONOTONIC in ns. ``sleep_until`` sleeps to an absolute deadline."""

    simulated = False

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    @staticmethod
    def sleep_until(t_ns: int) -> None:
        dt = t_ns - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt * 1e-9)


class SimClock:
    """Simulated time in ns, starting at ``start_ns``; ``sleep_until`` jumps forward (never back)."""

    simulated = True

    def __init__(self, start_ns: int = 0) -> None:
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def advance(self, dt_ns: int) -> int:
        if dt_ns < 0:
            raise ValueError("SimClock cannot go backwards")
        self._t += int(dt_ns)
        return self._t

    def sleep_until(self, t_ns: int) -> None:
        if t_ns > self._t:
            self._t = int(t_ns)
