"""The simulated drive's application: one CiA 402 axis in cyclic synchronous velocity (mode 9) - its power state
machine, its dynamics and limits, and its faults (raised by a limit, injected, or the reaction to a lost master).

``SimAxis(values, emcy, has_error_register)`` works on the drive's object dictionary values (``values``: the
dict of ``(index, sub) -> value`` that the protocol part, ``retinject.drivers.can.drive_sim.SimDrive``, serves over SDO
and PDOs) and reports EMCY codes through ``emcy(code)``; it knows nothing of CAN frames. Units: counts, counts/s,
counts/s^2, seconds.

- ``controlword(cw)``: the CiA 402 state machine (shutdown, switch on, enable operation, disable voltage, quick
  stop, fault reset on the rising edge of bit 7 -> EMCY 0x0000).
- ``advance(now)``: in OPERATION ENABLED the velocity follows 0x60FF with a first-order lag (0x2F01 sub 1, us)
  and the acceleration limit 0x60C5; position integrates velocity. Quick stop active ramps with 0x6085 (0x605A
  option code: 1..4 ramp then SWITCH ON DISABLED, 5..8 ramp and stay), fault reaction active ramps too unless
  0x605E = 0 (coast), then FAULT. Limits raise FAULT with an EMCY: |target| > 0x6080 -> 0x8400, beyond the software position limits
  0x607D moving outward -> 0x8612.
- ``fault(code)`` (FAULT via fault reaction, EMCY), ``abort_connection(code)`` (0x6007), ``jump_position``
  (encoder glitch), ``stalled`` (commands accepted, the axis stands still).
- ``sync_actuals()``: position / velocity actual and statusword into ``values``.
"""
from __future__ import annotations

import math
from typing import Callable

from retinject.vocab.cia402 import (CW_BIT_FAULT_RESET, DS402, EMCY_HEARTBEAT, EMCY_NO_ERROR, EMCY_POSITION_LIMIT,
                                EMCY_VELOCITY, MODE_CSV, SW_FOLLOWS_COMMAND, SW_INTERNAL_LIMIT, SW_PATTERN,
                                SW_REMOTE, SW_TARGET_REACHED)


class SimAxis:
    """One CiA 402 axis over a drive's object dictionary values (see the module docstring)."""

    def __init__(self, values: dict, emcy: Callable[[int], None], has_error_register: bool, t: float = 0.0) -> None:
        self.values = values
        self._emcy = emcy
        self._has_1001 = bool(has_error_register)
        self.t = float(t)  # the time the dynamics were advanced to (s)
        self.reset()

    def reset(self) -> None:
        """Power-on state: SWITCH ON DISABLED, at rest at 0, no injected fault."""
        self.stalled = False
        self.encoder_offset = 0.0  # counts added to the position actual value (injected encoder glitch)
        self.state = DS402.SWITCH_ON_DISABLED
        self.pos = 0.0
        self.vel = 0.0
        self._cw_prev = 0
        self._limit_active = False
        self._target_reached = False

    @property
    def statusword(self) -> int:
        sw = SW_PATTERN[self.state] | SW_REMOTE
        if self.state is DS402.OPERATION_ENABLED:
            sw |= SW_FOLLOWS_COMMAND
            if self._target_reached:
                sw |= SW_TARGET_REACHED
        if self._limit_active:
            sw |= SW_INTERNAL_LIMIT
        return sw

    def jump_position(self, counts: float) -> None:
        """Make the position actual value jump by ``counts`` (encoder glitch: the reading jumps, the motor
        does not move; a physical 0.5 mm step in one cycle is impossible for the stage)."""
        self.encoder_offset += float(counts)
        self.sync_actuals()

    def controlword(self, cw: int) -> None:
        """A controlword (0x6040) was written: the CiA 402 state machine's transitions."""
        s = self.state
        rising_reset = bool(cw & CW_BIT_FAULT_RESET) and not (self._cw_prev & CW_BIT_FAULT_RESET)
        self._cw_prev = cw
        if s is DS402.FAULT:
            if rising_reset:
                self.state = DS402.SWITCH_ON_DISABLED
                self.values[(0x603F, 0)] = 0
                if self._has_1001:
                    self.values[(0x1001, 0)] = 0
                self._emcy(EMCY_NO_ERROR)
            self.sync_actuals()
            return
        if s in (DS402.FAULT_REACTION_ACTIVE, DS402.NOT_READY) or (cw & CW_BIT_FAULT_RESET):
            return
        enabled = (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)
        if (cw & 0x02) == 0:  # disable voltage
            if s in enabled:
                self.state = DS402.SWITCH_ON_DISABLED
        elif (cw & 0x06) == 0x02:  # quick stop
            if s is DS402.OPERATION_ENABLED:
                self.state = DS402.QUICK_STOP_ACTIVE
            elif s in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.SWITCH_ON_DISABLED
        elif (cw & 0x07) == 0x06:  # shutdown
            if s in (DS402.SWITCH_ON_DISABLED, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED):
                self.state = DS402.READY_TO_SWITCH_ON
        elif (cw & 0x0F) == 0x07:  # switch on / disable operation
            if s in (DS402.READY_TO_SWITCH_ON, DS402.OPERATION_ENABLED):
                self.state = DS402.SWITCHED_ON
        elif (cw & 0x0F) == 0x0F:  # enable operation
            if s in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.OPERATION_ENABLED
            elif s is DS402.QUICK_STOP_ACTIVE and 5 <= self.values.get((0x605A, 0), 2) <= 8 and abs(self.vel) < 0.5:
                self.state = DS402.OPERATION_ENABLED
        self.sync_actuals()

    def fault(self, code: int, send_emcy: bool = True) -> None:
        """Enter FAULT (through FAULT REACTION ACTIVE when enabled and 0x605E ramps): 0x603F / 0x1001, EMCY."""
        if self.state in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE):
            return
        self.values[(0x603F, 0)] = code
        if self._has_1001:
            reg = 0x01 | (0x10 if (code & 0xFF00) == 0x8100 else 0) | (0x80 if (code & 0xF000) in (0x6000, 0x7000, 0x8000) and (code & 0xFF00) != 0x8100 else 0)
            self.values[(0x1001, 0)] = reg
        enabled = self.state in (DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)
        react = self.values.get((0x605E, 0), 2)
        self.state = DS402.FAULT_REACTION_ACTIVE if (enabled and react != 0) else DS402.FAULT
        if send_emcy:
            self._emcy(code)
        self.sync_actuals()

    def advance(self, now: float) -> None:
        """Dynamics from ``self.t`` to ``now`` (s)."""
        dt = now - self.t
        if dt <= 0:
            return
        self.t = now
        s = self.state
        vals = self.values
        tracking = s is DS402.OPERATION_ENABLED and vals[(0x6061, 0)] == MODE_CSV
        ramp = s in (DS402.QUICK_STOP_ACTIVE, DS402.FAULT_REACTION_ACTIVE)
        if self.stalled:  # commands accepted, the axis stands still (no fault of its own)
            self.vel = 0.0
            self._target_reached = False
            if ramp:
                self._ramp_done()
            self.sync_actuals()
            return
        if not tracking and self.vel == 0.0:
            if ramp:
                self._ramp_done()
            self.sync_actuals()
            return
        a_max = float(vals.get((0x60C5, 0), 200000) or 1e12)
        if tracking:
            target = vals[(0x60FF, 0)]
            vmax = vals.get((0x6080, 0), 0)
            if vmax and abs(target) > vmax:
                self.fault(EMCY_VELOCITY)
                return self._advance_after_fault(now, dt)
            tau = vals.get((0x2F01, 1), 5000) * 1e-6
        else:
            target = 0.0
            tau = 0.0
            if ramp and not (s is DS402.FAULT_REACTION_ACTIVE and vals.get((0x605E, 0), 2) == 0):
                a_max = float(vals.get((0x6085, 0), 100000) or a_max)
        n = max(1, min(2000, int(math.ceil(dt / 0.0005))))
        h = dt / n
        k = 1.0 - math.exp(-h / tau) if tau > 0 else 1.0
        dv_max = a_max * h
        v = self.vel
        pos = self.pos
        for _ in range(n):
            dv = (target - v) * k
            if dv > dv_max:
                dv = dv_max
            elif dv < -dv_max:
                dv = -dv_max
            v_new = v + dv
            pos += 0.5 * (v + v_new) * h
            v = v_new
        if not tracking and abs(v) < 1e-6:
            v = 0.0
        self.vel, self.pos = v, pos
        self._target_reached = tracking and abs(target - v) <= max(1.0, 0.01 * abs(target))
        self._limit_active = False
        if tracking:
            lo = vals.get((0x607D, 1), 0)
            hi = vals.get((0x607D, 2), 0)
            if lo < hi and ((pos > hi and v > 0) or (pos < lo and v < 0)):
                self._limit_active = True
                self.fault(EMCY_POSITION_LIMIT)
        if ramp and v == 0.0:
            self._ramp_done()
        self.sync_actuals()

    def _advance_after_fault(self, now: float, dt: float) -> None:
        self.t = now - dt
        self.advance(now)

    def _ramp_done(self) -> None:
        if self.state is DS402.FAULT_REACTION_ACTIVE:
            self.state = DS402.FAULT
        elif self.state is DS402.QUICK_STOP_ACTIVE and self.values.get((0x605A, 0), 2) in (0, 1, 2, 3, 4):
            self.state = DS402.SWITCH_ON_DISABLED

    def sync_actuals(self) -> None:
        v = self.values
        v[(0x6064, 0)] = max(-(2**31), min(2**31 - 1, int(round(self.pos + self.encoder_offset))))
        v[(0x606C, 0)] = max(-(2**31), min(2**31 - 1, int(round(self.vel))))
        v[(0x6041, 0)] = self.statusword

    def abort_connection(self, code: int = EMCY_HEARTBEAT) -> None:
        """The reaction of 0x6007 (abort connection option code) to a lost master: 1 fault, 2 disable voltage,
        3 quick stop."""
        opt = self.values.get((0x6007, 0), 3)
        if opt == 1:
            self.fault(code, send_emcy=False)
        elif opt == 2:
            if self.state in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED,
                              DS402.QUICK_STOP_ACTIVE):
                self.state = DS402.SWITCH_ON_DISABLED
        elif opt == 3:
            if self.state is DS402.OPERATION_ENABLED:
                self.state = DS402.QUICK_STOP_ACTIVE
            elif self.state in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.SWITCH_ON_DISABLED
