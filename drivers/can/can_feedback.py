"""What one cycle of the CiA 402 master learned: ``CanFeedback`` (views of the cycle kernel's preallocated
state, ``retinject.drivers.can.cycle_kernel``) and the master's ``Lifecycle`` (ros2_control style)."""
from __future__ import annotations

from enum import IntEnum

import numpy as np

from retinject.drivers.can import cycle_kernel as K
from retinject.vocab.cia402 import drive_fact
from retinject.vocab.states import Reason


class Lifecycle(IntEnum):
    """UNCONFIGURED (no comms) -> INACTIVE (drives enabled, zero velocity sent) -> ACTIVE (commands sent)."""

    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2


class CanFeedback:
    """What one cycle learned (index = axis, in ``can.nodes`` order); every array is a view of the cycle kernel's
    preallocated state (``retinject.drivers.can.cycle_kernel``), so nothing is copied per cycle.

    Arrays: ``pos_m`` (m), ``vel_m_s`` (m/s), ``pos_counts``, ``vel_counts`` (counts, counts/s), ``statusword``,
    ``state`` (``DS402``), ``nmt`` (last heartbeat state), ``fresh`` (cycles since the axis's last TPDO1),
    ``emcy`` (last EMCY code), ``response_ns`` (last response-probe round trip, ns),
    ``following_error_counts`` (expected minus measured position, counts; 0 while not supervised).
    Scalars: ``cycle``, ``t_ns``, ``lifecycle``, ``ok`` (all axes enabled and fresh, no
    fault latched), ``commanding`` (this cycle's set-points were the caller's), ``quick_stop``, ``reason``
    (first latched fault, ``Reason``), ``fault_node``, ``fault_code``, ``clamped`` (a set-point was limited this
    cycle), ``bus_state`` (0 active, 1 error passive, 2 bus-off), counters ``rx_frames``, ``bad_frames``,
    ``send_errors``.
    """

    def __init__(self, n: int, S: np.ndarray, F: np.ndarray) -> None:
        self.n_axes = n
        self._S = S
        ax = S[K.AX0:K.AX0 + K.NA * n].reshape(K.NA, n)
        fx = F[K.FX0:K.FX0 + K.NX * n].reshape(K.NX, n)
        self.pos_m = fx[K.X_POS_M]
        self.vel_m_s = fx[K.X_VEL_M_S]
        self.following_error_counts = fx[K.X_FE]
        self.pos_counts = ax[K.A_POS]
        self.vel_counts = ax[K.A_VEL]
        self.statusword = ax[K.A_SW]
        self.state = ax[K.A_ST]
        self.nmt = ax[K.A_NMT]
        self.fresh = ax[K.A_FRESH]
        self.emcy = ax[K.A_EMCY]
        self.response_ns = ax[K.A_LAT_NS]
        self.cycle = 0
        self.t_ns = 0
        self.lifecycle = Lifecycle.UNCONFIGURED
        self.reason = Reason.NONE
        self.fault_node = 0
        self.fault_axis = -1
        self.fault_code = 0

    def _flag(i):  # property factory over one slot of S
        return property(lambda self: bool(self._S[i]), lambda self, v: self._S.__setitem__(i, 1 if v else 0))

    def _count(i):
        return property(lambda self: int(self._S[i]), lambda self, v: self._S.__setitem__(i, int(v)))

    ok = _flag(K.G_OK)
    commanding = _flag(K.G_COMMANDING)
    clamped = _flag(K.G_CLAMPED)
    quick_stop = _flag(K.G_QS)
    bus_state = _count(K.G_BUS_STATE)
    rx_frames = _count(K.G_RX)
    bad_frames = _count(K.G_BAD)
    send_errors = _count(K.G_SEND_ERRORS)
    del _flag, _count

    def describe(self) -> str:
        """One line for logs (not for the cycle)."""
        if self.reason == Reason.NONE:
            return "ok" if self.ok else "not ok (no fault latched)"
        return f"{Reason(self.reason).name}: " + drive_fact(Reason(self.reason).name, self.fault_node,
                                                           self.fault_axis, self.fault_code)
