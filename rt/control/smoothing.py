"""Ruckig jerk-limited smoothing in the velocity interface, one ``update`` per control cycle.

Two degrees of freedom: 0 = insertion along the needle axis, 1 = axial Z (motion compensation).
Input/output parameter records are preallocated once. The target velocity is written by assigning a
*preallocated* Python list that is mutated in place (pybind11 copies it into the C++ array; a fresh
list literal would allocate each cycle, and index assignment into ``inp.target_velocity[i]`` would
write into a temporary copy and be lost). A Ruckig error result is reported, never raised: the caller
treats it as a fault and this class falls back to a plain acceleration-limited ramp to zero.
"""
from __future__ import annotations

from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError, Synchronization


class VelocitySmoother:
    """Jerk-limited velocity set-points for 2 DoF (m/s, m/s^2, m/s^3), period ``dt_s``."""

    def __init__(self, dt_s: float, v_limit: float, a_max: float, j_max: float) -> None:
        if not (dt_s > 0 and v_limit > 0 and a_max > 0 and j_max > 0):
            raise ValueError(f"smoother needs positive dt, v_limit, a_max, j_max; got {dt_s}, {v_limit}, {a_max}, {j_max}")
        self.dt = float(dt_s)
        self.a_max = float(a_max)
        self.j_max = float(j_max)
        self._otg = Ruckig(2, self.dt)
        self._inp = InputParameter(2)
        self._out = OutputParameter(2)
        inp = self._inp
        inp.control_interface = ControlInterface.Velocity
        inp.synchronization = Synchronization.No
        inp.max_velocity = [v_limit, v_limit]
        inp.max_acceleration = [a_max, a_max]
        inp.max_jerk = [j_max, j_max]
        self._zero3 = [0.0, 0.0]
        self._tv = [0.0, 0.0]  # preallocated target list, mutated in place
        self._last_tv0 = 0.0
        self._last_tv1 = 0.0
        self.v0 = 0.0  # newest set-points (read these, not out.new_velocity: no list per read)
        self.v1 = 0.0
        self.a0 = 0.0
        self.a1 = 0.0
        self.last_result = Result.Finished
        self.reset()

    def reset(self, v0: float = 0.0, v1: float = 0.0) -> None:
        """Start from rest (or from given velocities) with zero acceleration."""
        inp = self._inp
        inp.current_position = [0.0, 0.0]
        inp.current_velocity = [float(v0), float(v1)]
        inp.current_acceleration = [0.0, 0.0]
        self._tv[0] = float(v0)
        self._tv[1] = float(v1)
        inp.target_velocity = self._tv
        inp.target_acceleration = self._zero3
        self._last_tv0 = float(v0)
        self._last_tv1 = float(v1)
        self.v0, self.v1, self.a0, self.a1 = float(v0), float(v1), 0.0, 0.0

    def at_rest(self, insertion_only: bool = False) -> bool:
        """Set-points at (numerically) zero velocity and acceleration (DoF 0 only, or both)."""
        if not (-1e-12 < self.v0 < 1e-12 and -1e-9 < self.a0 < 1e-9):
            return False
        return insertion_only or (-1e-12 < self.v1 < 1e-12 and -1e-9 < self.a1 < 1e-9)

    def update(self, tv0: float, tv1: float) -> bool:
        """One cycle toward target velocities; True on success. On a Ruckig error: False, and the
        set-points follow an acceleration-limited ramp to zero instead."""
        inp = self._inp
        out = self._out
        res = Result.ErrorInvalidInput
        if tv0 - tv0 == 0.0 and tv1 - tv1 == 0.0:  # finite targets only (NaN/inf: error path)
            if tv0 == self._last_tv0 and tv1 == self._last_tv1 and self.last_result == Result.Finished:
                # target reached and unchanged: constant velocity, zero acceleration (what Ruckig would
                # return); skip the call. The position in ``inp`` is unused in the velocity interface.
                return True
            if tv0 != self._last_tv0 or tv1 != self._last_tv1:
                tv = self._tv
                tv[0] = tv0
                tv[1] = tv1
                inp.target_velocity = tv
                self._last_tv0 = tv0
                self._last_tv1 = tv1
            try:
                res = self._otg.update(inp, out)
            except RuckigError:  # the binding raises for invalid input instead of returning an error
                res = Result.ErrorInvalidInput
        self.last_result = res
        if res == Result.Working or res == Result.Finished:
            out.pass_to_input(inp)
            v = out.new_velocity
            a = out.new_acceleration
            self.v0 = v[0]
            self.v1 = v[1]
            self.a0 = a[0]
            self.a1 = a[1]
            return True
        # fallback 1: a jerk-limited stop (target velocity 0) from the current state
        tv = self._tv
        tv[0] = 0.0
        tv[1] = 0.0
        inp.target_velocity = tv
        self._last_tv0 = 0.0
        self._last_tv1 = 0.0
        try:
            res2 = self._otg.update(inp, out)
        except RuckigError:
            res2 = Result.ErrorInvalidInput
        if res2 == Result.Working or res2 == Result.Finished:
            out.pass_to_input(inp)
            v = out.new_velocity
            a = out.new_acceleration
            self.v0, self.v1, self.a0, self.a1 = v[0], v[1], a[0], a[1]
            return False
        # fallback 2 (Ruckig unusable): ramp to zero at a_max; restart Ruckig from that state next cycle
        dv = self.a_max * self.dt
        self.v0 = _toward_zero(self.v0, dv)
        self.v1 = _toward_zero(self.v1, dv)
        self.a0 = 0.0
        self.a1 = 0.0
        self.reset(self.v0, self.v1)
        return False


def _toward_zero(v: float, dv: float) -> float:
    if v > dv:
        return v - dv
    if v < -dv:
        return v + dv
    return 0.0
