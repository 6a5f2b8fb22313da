"""Latency compensation: where the tip is *now*, from an estimate of the past and drive feedback since.

A small preallocated ring of (t_ns, s_m, z_m) samples of drive feedback; at an estimate's acquisition
time ``t_acq_ns`` the ring interpolates the insertion travel s and the axial coordinate z the robot had
then; the predicted tip depth now is ``tip_z + (s_now - s_acq) * sin(angle) + (z_now - z_acq)``.
Stored in ``array.array`` buffers (raw int64/doubles: a store keeps no Python object alive, so the
ring neither allocates nor holds memory that changes with what it stores).
"""
from __future__ import annotations

from array import array


class FeedbackRing:
    """Ring of the last ``n`` feedback samples (t_ns int, s_m, z_m)."""

    def __init__(self, n: int) -> None:
        if n < 2:
            raise ValueError(f"FeedbackRing needs at least 2 slots, got {n}")
        self.n = int(n)
        self._t = array("q", bytes(8 * self.n))
        self._s = array("d", bytes(8 * self.n))
        self._z = array("d", bytes(8 * self.n))
        self.count = 0
        self._head = -1  # index of the newest sample

    def clear(self) -> None:
        self.count = 0
        self._head = -1

    def push(self, t_ns: int, s_m: float, z_m: float) -> None:
        """Add a sample; samples must come in non-decreasing time (an older one is ignored)."""
        h = self._head
        if self.count and t_ns < self._t[h]:
            return
        h += 1
        if h == self.n:
            h = 0
        self._head = h
        self._t[h] = t_ns
        self._s[h] = s_m
        self._z[h] = z_m
        if self.count < self.n:
            self.count += 1

    def interp(self, t_ns: int):
        """(s, z, ok) at time ``t_ns`` by linear interpolation; outside the stored span the nearest
        sample is returned with ok False (the span did not cover the time). Empty ring: (nan, nan, False)."""
        c = self.count
        if c == 0:
            return float("nan"), float("nan"), False
        n = self.n
        i = self._head
        T = self._t
        if t_ns >= T[i]:
            return self._s[i], self._z[i], t_ns == T[i]
        for _ in range(c - 1):
            j = i - 1
            if j < 0:
                j = n - 1
            tj = T[j]
            if tj <= t_ns:
                ti = T[i]
                w = (t_ns - tj) / (ti - tj) if ti != tj else 1.0
                S = self._s
                Z = self._z
                return S[j] + w * (S[i] - S[j]), Z[j] + w * (Z[i] - Z[j]), True
            i = j
        return self._s[i], self._z[i], False
