"""Motion supervision in the controller: does the needle move as commanded?

The controller's smoothed set-points (insertion speed ``v_insert``, axial speed ``v_z``, m/s) are integrated into
an expected insertion travel ``s`` and axial position ``z``; the drive feedback says where the needle is. When
the two differ by more than ``safety.max_motion_error_um`` + ``safety.motion_lag_ms`` x the recent peak commanded
speed, the commanded motion is not happening (a drive that accepts commands and stands still, a decoupled axis, a
wrong ``robot.kinematics``, or motion nobody commanded) and the controller stops with MOTION_MISMATCH. A needle
commanded at speed v that does not move is caught within ``window / v + lag`` (30 um at 0.3 mm/s + 100 ms =
0.2 s with the defaults). The same check runs per axis in the CAN driver (FOLLOWING_ERROR,
``drivers/can/cycle_kernel.py``); this one also sees what the axes cannot: a kinematics that maps the insertion
onto no axis motion.

Plain floats, no allocation that survives a call (the control cycle's rules).
"""
from __future__ import annotations


class MotionSupervisor:
    """``window_m``: allowed difference (m); ``lag_s``: allowed lag (s) at the recent peak commanded speed."""

    def __init__(self, window_m: float, lag_s: float) -> None:
        if not (window_m > 0.0 and lag_s > 0.0):
            raise ValueError(f"motion supervision needs a positive window and lag, got {window_m!r} m, {lag_s!r} s")
        self.window = float(window_m)
        self.lag = float(lag_s)
        self.reset()

    def reset(self) -> None:
        self.on = False  # the last set-points sent are supervised
        self.t_ns = 0
        self.v_s = self.v_z = 0.0
        self.exp_s = self.exp_z = 0.0
        self.pk_s = self.pk_z = 0.0
        self.err_s = self.err_z = 0.0  # expected - measured (m), for telemetry and tests

    def check(self, now_ns: int, s: float, z: float, valid: bool) -> bool:
        """Integrate the set-points sent last cycle up to ``now_ns`` and compare with the measured ``s``, ``z``
        (m). ``valid``: the feedback is trustworthy (drives ok, finite). True when the motion does not follow."""
        t_prev = self.t_ns
        self.t_ns = now_ns
        if not (self.on and valid and t_prev > 0 and now_ns > t_prev):
            self.exp_s = s
            self.exp_z = z
            self.pk_s = self.pk_z = 0.0
            self.err_s = self.err_z = 0.0
            return False
        dt = (now_ns - t_prev) * 1e-9
        keep = 1.0 - dt / self.lag
        if keep < 0.0:
            keep = 0.0
        self.exp_s += self.v_s * dt
        self.exp_z += self.v_z * dt
        a = self.v_s if self.v_s >= 0.0 else -self.v_s
        pk = self.pk_s * keep
        self.pk_s = a if a > pk else pk
        a = self.v_z if self.v_z >= 0.0 else -self.v_z
        pk = self.pk_z * keep
        self.pk_z = a if a > pk else pk
        es = self.exp_s - s
        ez = self.exp_z - z
        self.err_s = es
        self.err_z = ez
        lim_s = self.window + self.pk_s * self.lag
        lim_z = self.window + self.pk_z * self.lag
        return es > lim_s or es < -lim_s or ez > lim_z or ez < -lim_z

    def sent(self, v_s: float, v_z: float, supervise: bool) -> None:
        """The set-points (m/s) sent this cycle; ``supervise``: check them against the next feedback."""
        self.v_s = v_s
        self.v_z = v_z
        self.on = supervise
