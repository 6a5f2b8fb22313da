"""Robots for the lockstep harness (``protocols.Robot``): set-points in as axis velocities, drive feedback out.

* ``LagAxes``: a Cartesian 3-axis stage with a first-order velocity lag and an acceleration limit per axis
  (cheap, for control tests);
* ``CanRobot``: the real ``retinject.drivers.can.cia402_master.Cia402Master`` over an in-process python-can bus
  (``retinject.drivers.can.localbus.LocalBus``, a channel of its own per robot) to ``retinject.drivers.can.drive_sim.SimDrive`` axes
  served by ``DriveSimRunner.poll_once`` on the same simulated clock (start-up included).

The harness's ``retinject.rt.control.cycle.ControlCycle`` turns the feedback into travel and Z and the command into axis
velocities (``retinject.rt.kinematics``), as the daemon's control process does.
"""
from __future__ import annotations

import itertools
import os

import numpy as np

from retinject.vocab.clock import SimClock
from retinject.rt.kinematics import Kinematics

_CH = itertools.count()


class RobotError(Exception):
    """A robot could not be set up (wrong kinematics, drives did not start)."""


class LagAxes:
    """Cartesian stage: axis velocity follows its set-point with time constant ``tau_s`` and at most ``a_lim``
    m/s^2 (5x while quick-stopped); tip = tip0 + axis positions. Test affordances: ``ok`` False with
    ``fault_reason`` (the drives report a fault), ``overruns`` (reported as ``overruns_1s``)."""

    def __init__(self, cfg, tau_s: float = 0.008, a_lim: float = 20e-3) -> None:
        n = Kinematics.from_config(cfg).n_axes
        if n != 3:
            raise ValueError("LagAxes simulates a Cartesian 3-axis stage (robot.kinematics with 3 rows)")
        self.tau = float(tau_s)
        self.a_lim = float(a_lim)
        self.pos_m = np.zeros(3)
        self.vel_m_s = np.zeros(3)
        self._sp = np.zeros(3)
        self.tip0 = np.zeros(3)
        self.quick_stopped = False
        self.ok = True  # False: the drives report a fault (tests)
        self.fault_reason = 0  # Reason reported with ok False
        self.overruns = 0  # reported as overruns_1s (tests)
        self.startup_sim_s = 0.0

    @property
    def pos(self) -> np.ndarray:
        return self.pos_m

    @property
    def reason(self) -> int:
        return 0 if self.ok else int(self.fault_reason)

    def reset(self, tip0_xyz_m) -> None:
        self.tip0 = np.asarray(tip0_xyz_m, dtype=np.float64).copy()
        self.pos_m[:] = 0.0
        self.vel_m_s[:] = 0.0
        self._sp[:] = 0.0
        self.quick_stopped = False

    def feedback(self) -> LagAxes:
        return self

    def command(self, axis_vel_m_s, quick_stop: bool) -> None:
        if quick_stop:
            self.quick_stopped = True
        if self.quick_stopped:
            self._sp[:] = 0.0
        else:
            self._sp[:] = axis_vel_m_s

    def step(self, dt_s: float) -> None:
        a = (self._sp - self.vel_m_s) / max(self.tau, dt_s)
        a_lim = self.a_lim * (5.0 if self.quick_stopped else 1.0)
        np.clip(a, -a_lim, a_lim, out=a)
        v_new = self.vel_m_s + a * dt_s
        self.pos_m += 0.5 * (self.vel_m_s + v_new) * dt_s
        self.vel_m_s[:] = v_new

    def tip_xyz(self) -> np.ndarray:
        return self.tip0 + self.pos_m

    def axis_pos(self) -> np.ndarray:
        return self.pos_m

    def close(self) -> None:
        pass


class _CanView:
    """The master's feedback with the positions relative to the stage at ``reset`` (preallocated)."""

    def __init__(self, n: int) -> None:
        self.pos_m = np.zeros(n)
        self.vel_m_s = np.zeros(n)
        self.ok = False
        self.reason = 0


class CanRobot:
    """The CiA 402 master and simulated drives on a private in-process channel, in lockstep.

    ``reset(tip0)`` records the needle start (the stage is where start-up left it); ``command`` sets the axis
    velocity set-points (a quick stop once, on the first ESTOP cycle); ``step(dt)`` = one ``master.cycle``
    (reads the TPDOs of the previous SYNC, sends RPDOs + SYNC), the drives handle them and step their dynamics
    to now, then the robot's clock advances. ``tip_xyz`` is the true tip (drive positions), ``feedback`` what
    the master read from the bus."""

    def __init__(self, cfg) -> None:
        from retinject.drivers.can.cia402_master import Cia402Master
        from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive
        from retinject.drivers.can.localbus import LocalBus

        n_k = Kinematics.from_config(cfg).n_axes
        n = len(cfg.can.nodes)
        if n_k != n or n != 3:
            raise RobotError(f"CanRobot simulates a Cartesian 3-axis stage: robot.kinematics has {n_k} "
                             f"rows and can.nodes {n} entries (need 3 and 3)")
        self.clock = SimClock(0)
        ch = f"retinject-lockstep-{os.getpid()}-{next(_CH)}"
        self._bus_m = LocalBus(ch)
        self._bus_d = LocalBus(ch)
        cpm = float(cfg.robot.counts_per_mm)
        self.drives = [SimDrive(int(nid), counts_per_mm=cpm, start_s=0.0) for nid in cfg.can.nodes]
        self.runner = DriveSimRunner(self._bus_d, self.drives, clock=lambda: self.clock.now_ns() * 1e-9)
        self.master = Cia402Master(cfg, bus=self._bus_m, clock=self.clock)
        self._sp = np.zeros(n)
        self._pos = np.zeros(n)
        self._base = np.zeros(n)
        self._fb = _CanView(n)
        self.tip0 = np.zeros(3)
        self.quick_stopped = False

        def pump() -> None:
            self.clock.advance(1_000_000)
            self.runner.poll_once(self.clock.now_ns() * 1e-9)

        try:
            self.master.configure(pump=pump)
            self.master.activate()
        except Exception as e:  # Cia402StartupError / RuntimeError, with the node and object named
            self.close()
            raise RobotError(f"simulated drives did not start: {e}") from None
        self.startup_sim_s = self.clock.now_ns() * 1e-9

    def reset(self, tip0_xyz_m) -> None:
        self.tip0 = np.asarray(tip0_xyz_m, np.float64).copy()
        self._base = np.array([d.position_m for d in self.drives])
        self._sp[:] = 0.0
        self.quick_stopped = False

    def feedback(self) -> _CanView:
        f, v = self.master.fb, self._fb
        np.subtract(f.pos_m, self._base, out=v.pos_m)
        v.vel_m_s[:] = f.vel_m_s
        v.ok = bool(f.ok)
        v.reason = int(f.reason)
        return v

    def command(self, axis_vel_m_s, quick_stop: bool) -> None:
        if quick_stop and not self.quick_stopped:
            self.quick_stopped = True
            self.master.quick_stop()
        self._sp[:] = axis_vel_m_s

    def step(self, dt_s: float) -> None:
        now = self.clock.now_ns()
        self.master.cycle(self._sp, now)
        self.runner.poll_once(now * 1e-9)
        self.clock.advance(int(round(dt_s * 1e9)))

    def axis_pos(self) -> np.ndarray:
        for i, d in enumerate(self.drives):
            self._pos[i] = d.position_m - self._base[i]
        return self._pos

    def tip_xyz(self) -> np.ndarray:
        return self.tip0 + self.axis_pos()

    def close(self) -> None:
        for b in (self._bus_m, self._bus_d):
            try:
                b.shutdown()
            except Exception:
                pass
