"""One control cycle as ``read -> update -> write`` (the ros2_control pattern), around a ``Controller``.

The same object runs in the daemon's control process (``retinject.rt.daemon.control_proc``: drive feedback from the CAN
master, set-points back to it) and in the lockstep harness (``retinject.harness``: a simulated robot), so the
feedback record is assembled in one place and the set-points are turned into axis velocities in one place:

* ``read(t_ns, pos_m, vel_m_s, drives_ok, drive_reason, overruns)``: axis positions and velocities (m, m/s)
  -> insertion travel and Z (``retinject.rt.kinematics``) -> the ``FEEDBACK_DTYPE`` record, in one ``struct`` write;
  the pump's state and volume are set with ``pump(state, volume_ul)`` when they change;
* ``update(now_ns, op_cmd, op_reason, op_p)``: ``Controller.step`` on the feedback, the newest estimate
  (``self.est``, filled by the caller from its source) and an operator command -> the ``COMMAND_DTYPE`` record
  ``self.out``; returns the supervisor state;
* ``write()``: the command's insertion and Z speeds -> axis velocities (``self.axis_vel``, m/s); the caller
  sends them (and quick-stops the drives while ``quick_stop``).

Allocation-free after construction (``tests/test_control_alloc.py`` covers the controller; the records and
the axis-velocity array are preallocated here).
"""
from __future__ import annotations

import numpy as np

from retinject.vocab.estimate import empty_estimate
from retinject.vocab.records import FEEDBACK_DTYPE, empty_command, empty_feedback, record_buffer, record_struct

_FB_STRUCT = record_struct(FEEDBACK_DTYPE)
_NAN = float("nan")


class ControlCycle:
    """``controller``: a ``retinject.rt.control.controller.Controller``; ``kinematics``: a ``retinject.rt.kinematics.Kinematics``.
    ``est`` / ``fb`` / ``out``: preallocated 0-d records (pass your own, e.g. a shared-memory view, to use it)."""

    def __init__(self, controller, kinematics, est=None, fb=None, out=None) -> None:
        self.controller = controller
        self.kin = kinematics
        self.est = empty_estimate() if est is None else est
        self.fb = empty_feedback() if fb is None else fb
        self.out = empty_command() if out is None else out
        self._fb_mv = record_buffer(self.fb, FEEDBACK_DTYPE, True)
        self.axis_vel = np.zeros(kinematics.n_axes)
        self.pump_state = 0
        self.pump_volume_ul = 0.0
        self.s = self.z = self.v_s = self.v_z = 0.0  # the last feedback's travel, Z and their velocities (m, m/s)

    def reset(self, now_ns: int) -> None:
        """A fresh insertion: the controller back to INIT, the records cleared (feedback: drives not ok)."""
        self.est[()] = empty_estimate()
        self.out[()] = empty_command()
        self.fb[()] = empty_feedback()
        self.pump_state = 0
        self.pump_volume_ul = 0.0
        self.controller.reset(now_ns)

    def pump(self, state: int, volume_ul: float) -> None:
        """The pump's state (``PumpState``) and the volume infused so far (ul), from the next ``read`` on."""
        self.pump_state = int(state)
        self.pump_volume_ul = float(volume_ul)

    def read(self, t_ns: int, pos_m, vel_m_s, drives_ok: bool, drive_reason: int, overruns: int = 0) -> None:
        """Drive feedback sampled at ``t_ns``: axis positions (m) and velocities (m/s), whether every drive is
        enabled without fault, the drive fault's ``Reason`` (0 none), control periods missed in the last second."""
        kin = self.kin
        s, z = kin.insertion_of_axes(pos_m)
        vs, vz = kin.insertion_of_axes(vel_m_s)
        self.s, self.z, self.v_s, self.v_z = s, z, vs, vz
        mv = self._fb_mv
        ok = 1 if drives_ok else 0
        if mv is not None:
            _FB_STRUCT.pack_into(mv, 0, t_ns, s, vs, z, vz, ok, int(drive_reason), self.pump_state,
                                 self.pump_volume_ul, int(overruns))
        else:
            self.fb[()] = (t_ns, s, vs, z, vz, ok, int(drive_reason), self.pump_state, self.pump_volume_ul, int(overruns))

    def update(self, now_ns: int, op_cmd: int = 0, op_reason: int = 0, op_p: float = _NAN) -> int:
        """One ``Controller.step``; returns the supervisor state after it."""
        out = self.out
        self.controller.step(now_ns, self.est, self.fb, op_cmd, out, op_reason, op_p)
        return int(out["state"])

    def write(self) -> np.ndarray:
        """The axis velocities (m/s) of this cycle's set-points (``self.axis_vel``, overwritten every cycle)."""
        out = self.out
        return self.kin.axis_velocity(float(out["v_insert_m_s"]), float(out["v_z_m_s"]), self.axis_vel)

    @property
    def quick_stop(self) -> bool:
        """True while the controller asks for the drives' quick stop (ESTOP)."""
        return bool(self.out["quick_stop"])
