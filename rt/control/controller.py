"""The control step: supervisor + targeting law + safety envelope + Ruckig, once per control cycle.

``Controller(cfg).step(now_ns, est_rec, fb_rec, op_cmd, out_rec)`` reads the newest estimate
(``rt.estimate.ESTIMATE_DTYPE``, 0-d record), the drive feedback (``FEEDBACK_DTYPE``) and an operator
``Command`` and writes one ``COMMAND_DTYPE`` record. It does no I/O, never raises for faults (they are
states and reasons) and allocates nothing that survives the cycle (see ``tests/test_control_alloc.py``).

Targeting (``control.method``):
  * ``virtual_layer``: each new estimate gives the tip and the ILM/RPE at its A-scan; the controller
    computes ``L_target = ilm + p (rpe - ilm)`` with its own ``p`` and drives with paper eq. 3
    (``law.virtual_layer_speed``) on the *predicted* distance (latency compensation);
  * ``fixed_point``: the target point is computed once from the estimate at START and turned into a
    travel along the needle axis; the needle advances at ``v_max`` until the robot has travelled that
    far (braking anticipated), the image is never used again for targeting.

Latency compensation: the estimate describes the tip at ``t_acq_ns``; drive feedback since then says how
far the needle moved: ``tip_now = tip_z + (s_now - s(t_acq)) sin(angle) + (z_now - z(t_acq))``.
With ``control.compression_prediction`` the layer is also predicted to follow a fraction ``k`` of that
motion (``k`` learnt from consecutive frames, 0..1: how much the retina is dented with the tip).

After arrival (HOLD) small corrective motions both ways keep the tip on the layer; after ``hold_s`` and
once settled, INJECT (pump_cmd INFUSE, position still held) until the pump reports DONE, then INJECTED,
waiting for the operator's RETRACT (or ``control.auto_retract``). ``pump_cmd`` is a level: INFUSE
while the pump should infuse, STOP while it must be stopped, NONE when it does not matter.

Many insertions per run: the operator's RESET (in IDLE, DONE, FAULT or ESTOP, refused while the needle may
be in the tissue, see ``reset_refusal``) starts HOMING: a jerk-limited move back to the start pose (travel
and Z where the drives first became ready) at ``control.retract_speed``, then INIT with CF_AWAIT_ARM set.
``arm(index, epoch_ns, p)`` (from the control process, once the next insertion is set up: a new eye in
simulation) forgets everything of the last insertion, accepts only estimates acquired after ``epoch_ns``
and lets INIT go to IDLE. START may carry a new target ``p`` (``step(..., op_p=p)``).
"""
from __future__ import annotations

import math
import struct

from rt.estimate import ESTIMATE_DTYPE, F_BAD_INPUT, F_LAYERS_FOUND, F_NEEDLE_FOUND
from rt.states import Command, Reason, State

from . import law
from .envelope import Envelope
from .latency import FeedbackRing
from .records import (
    COMMAND_DTYPE,
    CF_BACKOFF,
    CF_ESTIMATE_INVALID,
    CF_AWAIT_ARM,
    CF_HOLD_SETTLED,
    CF_IN_TISSUE,
    CF_MOTION_COMP,
    CF_NEW_ESTIMATE,
    CF_PREDICTED,
    CF_REFUSED,
    CF_RUCKIG_FALLBACK,
    CF_SPEED_CLAMPED,
    FEEDBACK_DTYPE,
    PumpCmd,
    PumpState,
    record_buffer,
    record_struct,
)
from .smoothing import VelocitySmoother
from .supervisor import Supervisor, command_allowed

#: the needle counts as out of the tissue once its travel is this far (m, along the axis) behind the point
#: where it crossed the ILM; RESET is refused before that
RESET_CLEARANCE_M = 50e-6
#: HOMING: arrived when both coordinates are this close to the start pose (m) and the smoother is at rest
HOME_TOL_M = 5e-6

_NAN = float("nan")
_EI = {n: i for i, n in enumerate(ESTIMATE_DTYPE.names)}
_EST_STRUCT = record_struct(ESTIMATE_DTYPE)
_FB_STRUCT = record_struct(FEEDBACK_DTYPE)
_OUT_STRUCT = record_struct(COMMAND_DTYPE)
_SEQ_OFF = ESTIMATE_DTYPE.fields["frame_seq"][1]
_INT64 = struct.Struct("<q")
_FB_NAMES = ("t_ns", "s_m", "v_s_m_s", "z_m", "v_z_m_s", "drives_ok", "drive_reason", "pump_state", "pump_volume_ul", "overruns_1s")
assert FEEDBACK_DTYPE.names == _FB_NAMES, "step() unpacks the feedback record in this order"

# ints for the cycle (IntEnum comparisons are slower than int ones)
_INIT, _IDLE, _APPROACH, _INSERT, _PAUSED = int(State.INIT), int(State.IDLE), int(State.APPROACH), int(State.INSERT), int(State.PAUSED)
_HOLD, _INJECT, _INJECTED, _RETRACT, _DONE = int(State.HOLD), int(State.INJECT), int(State.INJECTED), int(State.RETRACT), int(State.DONE)
_STOPPING, _FAULT, _ESTOP = int(State.STOPPING), int(State.FAULT), int(State.ESTOP)
_HOMING = int(State.HOMING)
_RESET = int(Command.RESET)
_P_NONE, _P_INFUSE, _P_STOP = int(PumpCmd.NONE), int(PumpCmd.INFUSE), int(PumpCmd.STOP)
_PS_INFUSING, _PS_DONE, _PS_FAULT = int(PumpState.INFUSING), int(PumpState.DONE), int(PumpState.FAULT)
_MC_STATES = frozenset({_APPROACH, _INSERT, _PAUSED, _HOLD, _INJECT, _INJECTED, _RETRACT})
_HOLDING = frozenset({_HOLD, _INJECT, _INJECTED})


class Controller:
    """One insertion's control. ``cfg``: ``retinject.config.Config``; ``frame_period_s``: the OCT frame
    period the estimate-age limit is counted in (default ``cfg.sim.frame_period``)."""

    def __init__(self, cfg, geom=None, frame_period_s: float | None = None) -> None:
        c, sf = cfg.control, cfg.safety
        self.cfg = cfg
        self.geom = geom
        self.rate_hz = float(c.rate_hz)
        self.dt_ns = int(round(1e9 / self.rate_hz))
        self.dt = self.dt_ns * 1e-9
        self.fixed_point = c.method == "fixed_point"
        self.p = float(c.target_p)
        self.v_max = float(c.v_max)
        self.v_min = float(c.v_min)
        self.alpha = float(c.alpha)
        self.a_max = float(c.a_max)
        self.j_max = float(c.j_max)
        self.latcomp = bool(c.latency_compensation)
        self.compression = bool(c.compression_prediction)
        self.hold_ns = int(round(c.hold_s * 1e9))
        self.hold_gain = float(c.hold_gain)
        self.hold_tol = float(c.hold_tolerance)
        self.hold_deadband = float(c.hold_deadband)
        self.hold_v_max = min(float(c.hold_v_max), float(sf.v_limit))
        self.auto_inject = bool(c.auto_inject)
        self.auto_start = bool(c.auto_start)
        self.auto_retract = bool(c.auto_retract)
        self.retract_dist = float(c.retract)
        self.retract_speed = min(float(c.retract_speed), float(sf.v_limit))
        self.mc = bool(c.motion_compensation)
        self.mc_gain = float(c.mc_gain)
        self.min_conf = float(sf.min_confidence)
        self.backoff_dist = float(sf.backoff)
        self.max_eye_jump = float(sf.max_eye_jump)
        self.sin_a = math.sin(math.radians(cfg.robot.insertion_angle_deg))
        fp = float(cfg.sim.frame_period if frame_period_s is None else frame_period_s)
        self.frame_period_s = fp
        self.env = Envelope(cfg, fp)
        pump = cfg.pump
        # injection must finish within 1.5x its nominal time plus the pump timeout, else PUMP_FAULT
        self.inject_timeout_ns = int((1.5 * pump.volume_ul / pump.rate_ul_min * 60.0 + 2.0 * pump.timeout_s) * 1e9)
        self.pump_start_timeout_ns = int(2.0 * pump.timeout_s * 1e9 + 0.5e9)
        n = int(math.ceil((sf.max_estimate_age_frames + 2.0) * fp * self.rate_hz)) + 16
        self.ring = FeedbackRing(n)
        self.smoother = VelocitySmoother(self.dt, float(sf.v_limit), self.a_max, self.j_max)
        self.sup = Supervisor()
        self._est_obj = self._fb_obj = self._out_obj = None
        self._est_mv = self._fb_mv = self._out_mv = None
        self.p0 = self.p
        self.reset(0)

    # ------------------------------------------------------------------ state
    def reset(self, now_ns: int) -> None:
        """Back to INIT at rest; forgets estimates, targets and counters."""
        self.sup.reset(now_ns)
        self.ring.clear()
        self.smoother.reset()
        self.cycle = 0
        self.last_seq = -1
        self.has_est = False
        self.e_seq = -1
        self.e_tacq = 0
        self.e_tip = self.e_ilm = self.e_rpe = self.e_thick = _NAN
        self.e_sacq = self.e_zacq = 0.0
        self.e_med = _NAN
        self.e_med_vel = 0.0
        self.prev_tip = _NAN
        self.prev_L = _NAN
        self.k_comp = 0.0
        self.invalid_count = 0
        self.invalid_reason = int(Reason.ESTIMATE_INVALID)
        self.eye_jump = False
        self.contacted = False
        self.s_contact = 0.0
        self.s_start = 0.0
        self.s_goal = _NAN  # fixed point: travel at which the target point is reached
        self.retract_goal = _NAN
        self.backoff = False
        self.backoff_goal = _NAN
        self.stop_reason = 0
        self.resume_state = _APPROACH
        self.z_mc0 = 0.0
        self.med0 = _NAN
        self.pump_seen = False
        self.refused_count = 0
        self.clamp_count = 0
        self.ruckig_errors = 0
        self.last_refused = 0
        self.p = self.p0
        self.home_tvz = 0.0
        self.home_set = False  # start pose (travel, Z) recorded when the drives first became ready
        self.s_home = self.z_home = 0.0
        self.await_arm = False
        self.epoch_ns = 0  # estimates acquired at or before this are ignored (the last insertion's eye)
        self.insertion = 0
        self.last_s = 0.0

    def _forget_insertion(self) -> None:
        """Everything one insertion learnt: estimates, targets, contact, back-off (not the feedback ring)."""
        self.last_seq = -1
        self.has_est = False
        self.e_seq = -1
        self.e_tacq = 0
        self.e_tip = self.e_ilm = self.e_rpe = self.e_thick = _NAN
        self.e_sacq = self.e_zacq = 0.0
        self.e_med = _NAN
        self.e_med_vel = 0.0
        self.prev_tip = _NAN
        self.prev_L = _NAN
        self.k_comp = 0.0
        self.invalid_count = 0
        self.invalid_reason = int(Reason.ESTIMATE_INVALID)
        self.eye_jump = False
        self.contacted = False
        self.s_contact = 0.0
        self.s_goal = _NAN
        self.retract_goal = _NAN
        self.backoff = False
        self.backoff_goal = _NAN
        self.stop_reason = 0
        self.resume_state = _APPROACH
        self.med0 = _NAN
        self.pump_seen = False

    def in_tissue(self, s: float | None = None) -> bool:
        """True while the needle may be in the tissue: it crossed the ILM in this insertion and has not
        backed out by ``RESET_CLEARANCE_M`` since (travel ``s``, default the last feedback)."""
        s = self.last_s if s is None else s
        return bool(self.contacted and s - self.s_contact > -RESET_CLEARANCE_M)

    def reset_refusal(self, s: float | None = None) -> str:
        """Why RESET is refused now ('' when it is accepted)."""
        st = self.sup.state
        if st == _HOMING or (st == _INIT and self.await_arm):
            return "a reset is already in progress"
        if not command_allowed(st, _RESET):
            return f"reset is not possible in {State(st).name}: finish, stop or retract the insertion first"
        if self.in_tissue(s):
            s = self.last_s if s is None else s
            return (f"the needle may be inside the retina ({(s - self.s_contact) * 1e6:.0f} um past the ILM entry "
                    f"point): retract first")
        return ""

    def arm(self, index: int, epoch_ns: int, p: float | None = None) -> bool:
        """Arm insertion ``index`` after a reset (called by the control process between steps): forget the
        last insertion, use only estimates acquired after ``epoch_ns``; INIT may then go to IDLE. ``p``: a new
        target relative depth (None/NaN: the configured ``control.target_p``; START may still change it).
        False (nothing changed) unless homed and waiting for it."""
        if not self.await_arm or self.sup.state != _INIT:
            return False
        self._forget_insertion()
        self.epoch_ns = int(epoch_ns)
        self.insertion = int(index)
        self.p = float(p) if (p is not None and p == p and 0.0 < p < 1.0) else self.p0
        self.await_arm = False
        return True

    @property
    def state(self) -> State:
        return State(self.sup.state)

    # ------------------------------------------------------------------ estimate intake (once per frame)
    def _take_estimate(self, t, now_ns: int) -> bool:
        flags = t[_EI["flags"]]
        tip = t[_EI["tip_z_m"]]
        ilm = t[_EI["ilm_z_m"]]
        rpe = t[_EI["rpe_z_m"]]
        tacq = t[_EI["t_acq_ns"]]
        conf = t[_EI["confidence"]]
        if tacq <= self.epoch_ns:  # acquired before this insertion was armed (the last eye): ignored
            return True
        if flags & F_BAD_INPUT:
            self.invalid_reason = int(Reason.BAD_FRAME)
        elif not flags & F_NEEDLE_FOUND:
            self.invalid_reason = int(Reason.NO_NEEDLE)
        elif not flags & F_LAYERS_FOUND:
            self.invalid_reason = int(Reason.NO_LAYERS)
        elif not (conf >= self.min_conf and rpe - ilm > 0.0 and tip == tip and tacq <= now_ns and tacq > 0):
            self.invalid_reason = int(Reason.ESTIMATE_INVALID)
        else:
            self.invalid_count = 0
            s_acq, z_acq, _ = self.ring.interp(tacq)
            thick = rpe - ilm
            L = ilm + self.p * thick
            if self.compression and self.has_est:
                dtip = tip - self.prev_tip
                if dtip > 10e-6 or dtip < -10e-6:
                    k = (L - self.prev_L) / dtip
                    k = 0.0 if k < 0.0 else (1.0 if k > 1.0 else k)
                    self.k_comp = 0.7 * self.k_comp + 0.3 * k
            med = t[_EI["ilm_median_z_m"]]
            if med == med:
                if self.e_med == self.e_med and tacq > self.e_tacq:
                    d = med - self.e_med
                    if d > self.max_eye_jump or d < -self.max_eye_jump:
                        self.eye_jump = True
                    self.e_med_vel = d / ((tacq - self.e_tacq) * 1e-9)
                self.e_med = med
            self.prev_tip = tip
            self.prev_L = L
            self.e_seq = t[_EI["frame_seq"]]
            self.e_tacq = tacq
            self.e_tip = tip
            self.e_ilm = ilm
            self.e_rpe = rpe
            self.e_thick = thick
            self.e_sacq = s_acq if s_acq == s_acq else 0.0
            self.e_zacq = z_acq if z_acq == z_acq else 0.0
            self.has_est = True
            return True
        self.invalid_count += 1
        return False

    # ------------------------------------------------------------------ operator commands
    def _command(self, cmd: int, now_ns: int, s: float, z: float, drives_ok: int, age_ns: int) -> bool:
        sup = self.sup
        st = sup.state
        if not command_allowed(st, cmd):
            return False
        if cmd == Command.START:
            return self._start(now_ns, s, z, drives_ok, age_ns, int(Reason.OPERATOR_START))
        if cmd == Command.PAUSE:
            self.resume_state = st
            return sup.go(_PAUSED, int(Reason.OPERATOR_PAUSE), now_ns)
        if cmd == Command.RESUME:
            if not drives_ok:
                return False
            return sup.go(self.resume_state, int(Reason.OPERATOR_RESUME), now_ns)
        if cmd == Command.STOP:
            self.stop_reason = int(Reason.OPERATOR_STOP)
            self.backoff = False
            return sup.go(_STOPPING, int(Reason.OPERATOR_STOP), now_ns)
        if cmd == Command.RETRACT:
            if not drives_ok:
                return False
            return self._retract(now_ns, s, int(Reason.OPERATOR_RETRACT))
        if cmd == Command.ESTOP:
            self.stop_reason = int(Reason.OPERATOR_ESTOP)
            return sup.go(_ESTOP, int(Reason.OPERATOR_ESTOP), now_ns)
        if cmd == Command.INJECT:
            self.pump_seen = False
            return sup.go(_INJECT, int(Reason.OPERATOR_INJECT), now_ns)
        if cmd == _RESET:
            if self.reset_refusal(s) or not drives_ok or not self.home_set:
                return False
            self.backoff = False
            self.pump_seen = False
            return sup.go(_HOMING, int(Reason.OPERATOR_RESET), now_ns)
        return False

    def _start(self, now_ns, s, z, drives_ok, age_ns, reason) -> bool:
        """IDLE -> APPROACH; needs enabled drives and a fresh valid estimate (the first B5-scan)."""
        if not (drives_ok and self.has_est and 0 <= age_ns <= self.env.max_age_ns and self.invalid_count == 0):
            return False
        self.s_start = s
        self.contacted = False
        self.eye_jump = False
        if self.fixed_point:
            L = self.e_ilm + self.p * self.e_thick
            self.s_goal = self.e_sacq + (L - self.e_tip) / self.sin_a
        self.z_mc0 = z
        self.med0 = self.e_med
        return self.sup.go(_APPROACH, reason, now_ns)

    def _retract(self, now_ns, s, reason) -> bool:
        self.retract_goal = s - self.retract_dist
        self.backoff = False
        return self.sup.go(_RETRACT, reason, now_ns)

    def _fault(self, reason: int, now_ns: int, s: float, back_off: bool) -> None:
        self.stop_reason = reason
        if back_off and self.backoff_dist > 0.0:
            self.backoff = True
            self.backoff_goal = s - self.backoff_dist
        elif not back_off:
            self.backoff = False
        self.sup.go(_STOPPING, reason, now_ns)

    # ------------------------------------------------------------------ the cycle
    def step(self, now_ns: int, est_rec, fb_rec, op_cmd: int, out_rec, op_p: float = _NAN) -> None:
        """One control cycle: see the module docstring. Writes ``out_rec`` (0-d COMMAND_DTYPE). ``op_p``: a
        new target relative depth that comes with a START (NaN: keep the current one).

        The records are bound (raw-buffer views cached) on the first call with a new record object; a
        record of the wrong dtype is a wiring error and raises TypeError there, before any state changes."""
        if fb_rec is not self._fb_obj:
            self._fb_mv = record_buffer(fb_rec, FEEDBACK_DTYPE, False)
            self._fb_obj = fb_rec
        if est_rec is not self._est_obj:
            self._est_mv = record_buffer(est_rec, ESTIMATE_DTYPE, False)
            self._est_obj = est_rec
        if out_rec is not self._out_obj:
            self._out_mv = record_buffer(out_rec, COMMAND_DTYPE, True)
            self._out_obj = out_rec
        self.cycle += 1
        sup = self.sup
        env = self.env
        flags = 0
        mv = self._fb_mv
        t_fb, s, vs, z, vz, drives_ok, drive_reason, pump_state, pump_vol, overruns = (
            _FB_STRUCT.unpack_from(mv) if mv is not None else fb_rec.item())
        ring = self.ring
        fb_finite = s - s == 0.0 and z - z == 0.0  # False for NaN and inf
        if fb_finite:
            ring.push(t_fb, s, z)
        elif ring.count:
            s = ring._s[ring._head]
            z = ring._z[ring._head]
        else:
            s = z = 0.0
        self.last_s = s

        # newest estimate (full read only when its frame_seq changed)
        mv = self._est_mv
        seq = _INT64.unpack_from(mv, _SEQ_OFF)[0] if mv is not None else int(est_rec["frame_seq"])
        if seq != self.last_seq:
            self.last_seq = seq
            flags |= CF_NEW_ESTIMATE
            if not self._take_estimate(_EST_STRUCT.unpack_from(mv) if mv is not None else est_rec.item(), now_ns):
                flags |= CF_ESTIMATE_INVALID
        elif self.invalid_count:
            flags |= CF_ESTIMATE_INVALID

        # prediction of where the tip is now relative to the layers
        if self.has_est:
            age_ns = now_ns - self.e_tacq
            if self.latcomp:
                d_tip = (s - self.e_sacq) * self.sin_a + (z - self.e_zacq)
                flags |= CF_PREDICTED
            else:
                d_tip = 0.0
            tip = self.e_tip + d_tip
            ilm = self.e_ilm
            thick = self.e_thick
            L = ilm + self.p * thick
            if self.compression:
                L += self.k_comp * d_tip
            dist = L - tip
            rel = (tip - ilm) / thick
            rpe_gap = self.e_rpe - tip
        else:
            age_ns = -1
            tip = dist = rel = thick = _NAN
            rpe_gap = _NAN

        # operator command
        refused = 0
        if op_cmd:
            p_old = self.p
            if op_cmd == Command.START and op_p == op_p and 0.0 < op_p < 1.0 and sup.state == _IDLE:
                self.p = op_p  # the target of this insertion (restored below if START is refused)
            if not self._command(op_cmd, now_ns, s, z, drives_ok, age_ns):
                self.p = p_old
                refused = op_cmd
                self.last_refused = op_cmd
                self.refused_count += 1
                flags |= CF_REFUSED

        # supervisor automatic transitions + targeting law
        st = sup.state
        tv = 0.0
        pump_cmd = _P_NONE
        if st == _INIT:
            if drives_ok and fb_finite and not self.await_arm:
                if not self.home_set:
                    self.home_set = True
                    self.s_home = s
                    self.z_home = z
                sup.go(_IDLE, int(Reason.DRIVES_READY), now_ns)
        elif st == _HOMING:
            pump_cmd = _P_STOP
            rem = s - self.s_home
            brake = law.braking_distance(self.smoother.v0, self.a_max, self.j_max, self.smoother.a0)
            if rem > brake and rem > HOME_TOL_M:
                tv = -self.retract_speed
            elif rem < -brake and rem < -HOME_TOL_M:
                tv = self.retract_speed
            ez = self.z_home - z
            if ez > HOME_TOL_M or ez < -HOME_TOL_M:
                tvz = 2.0 * ez
                lim = self.retract_speed
                tvz = lim if tvz > lim else (-lim if tvz < -lim else tvz)
            else:
                tvz = 0.0
            self.home_tvz = tvz
            if tv == 0.0 and tvz == 0.0 and -HOME_TOL_M - brake <= rem <= HOME_TOL_M + brake and self.smoother.at_rest(True):
                self._forget_insertion()
                self.await_arm = True
                sup.go(_INIT, int(Reason.HOMED), now_ns)
        elif st == _IDLE:
            if self.auto_start:
                self._start(now_ns, s, z, drives_ok, age_ns, int(Reason.OPERATOR_START))
        elif st == _APPROACH or st == _INSERT:
            if not self.contacted and rel >= 0.0:
                self.contacted = True
                self.s_contact = s - (tip - ilm) / self.sin_a
                if st == _APPROACH:
                    sup.go(_INSERT, int(Reason.ILM_CONTACT), now_ns)
            if self.fixed_point:
                tv = law.fixed_point_speed(self.s_goal - s, self.smoother.v0, self.v_max, self.a_max, self.j_max, self.smoother.a0)
                if tv == 0.0:
                    sup.go(_HOLD, int(Reason.TARGET_REACHED), now_ns)
            elif sup.state == _INSERT and law.arrived(dist, thick, self.alpha):
                sup.go(_HOLD, int(Reason.TARGET_REACHED), now_ns)
            else:
                tv = law.virtual_layer_speed(dist, thick, rel, self.v_max, self.v_min, self.alpha)
        elif st in _HOLDING:
            if self.fixed_point:
                err_axis = self.s_goal - s
            else:
                err_axis = dist / self.sin_a
            tv = law.hold_speed(err_axis, self.hold_gain, self.hold_v_max, self.hold_deadband / self.sin_a)
            err_ax = err_axis * self.sin_a
            settled = -self.hold_tol <= err_ax <= self.hold_tol
            if settled:
                flags |= CF_HOLD_SETTLED
            if st == _HOLD:
                if self.auto_inject and settled and now_ns - sup.since_ns >= self.hold_ns:
                    self.pump_seen = False
                    sup.go(_INJECT, int(Reason.HOLD_SETTLED), now_ns)
                    pump_cmd = _P_INFUSE
            elif st == _INJECT:
                pump_cmd = _P_INFUSE
                if pump_state == _PS_INFUSING:
                    self.pump_seen = True
                elif pump_state == _PS_DONE and self.pump_seen:
                    sup.go(_INJECTED, int(Reason.INJECTION_DONE), now_ns)
                    pump_cmd = _P_NONE
                if sup.state == _INJECT:
                    waited = now_ns - sup.since_ns
                    if pump_state == _PS_FAULT or waited > self.inject_timeout_ns or (
                            not self.pump_seen and waited > self.pump_start_timeout_ns):
                        self._fault(int(Reason.PUMP_FAULT), now_ns, s, False)
                        tv = 0.0
                        pump_cmd = _P_STOP
            elif st == _INJECTED:
                if self.auto_retract:
                    self._retract(now_ns, s, int(Reason.AUTO_RETRACT))
                    tv = 0.0
        elif st == _RETRACT:
            pump_cmd = _P_STOP
            rem = s - self.retract_goal
            if rem > law.braking_distance(self.smoother.v0, self.a_max, self.j_max, self.smoother.a0):
                tv = -self.retract_speed
            elif self.smoother.at_rest(True):
                sup.go(_DONE, int(Reason.RETRACT_DONE), now_ns)
        elif st == _STOPPING or st == _FAULT or st == _ESTOP:
            pump_cmd = _P_STOP

        # safety envelope, every cycle, independent of the law
        st = sup.state
        travel = s - self.s_contact if self.contacted else 0.0
        reason, back = env.check(st, drives_ok, drive_reason, fb_finite, overruns, self.has_est, age_ns,
                                 self.invalid_count, self.invalid_reason, self.eye_jump, rel, rpe_gap,
                                 self.contacted, travel)
        if reason and st != _STOPPING and st != _FAULT and st != _ESTOP and st != _DONE and st != _INIT:
            self._fault(reason, now_ns, s, back)
            pump_cmd = _P_STOP
        st = sup.state
        if st == _STOPPING or st == _FAULT:
            pump_cmd = _P_STOP
            if drives_ok and fb_finite and not self.backoff and self.has_est and self.contacted and self.smoother.at_rest(True):
                r2 = env.depth_violated(rel, rpe_gap)
                if r2 and self.backoff_dist > 0.0:  # still (or again) deeper than allowed once at rest: back off again
                    self._fault(r2, now_ns, s, True)
                    st = sup.state
            if not (drives_ok and fb_finite):
                self.backoff = False
            tv = 0.0
            if self.backoff:
                flags |= CF_BACKOFF
                rem = s - self.backoff_goal
                if rem > law.braking_distance(self.smoother.v0, self.a_max, self.j_max, self.smoother.a0):
                    tv = -self.retract_speed
                else:
                    self.backoff = False
            if st == _STOPPING and not self.backoff and self.smoother.at_rest():
                sup.go(_FAULT, self.stop_reason, now_ns)
        elif st == _ESTOP:
            tv = 0.0
            pump_cmd = _P_STOP
        elif st == _PAUSED or st == _DONE or st == _IDLE or st == _INIT:
            tv = 0.0

        # axial motion compensation (second DoF); HOMING brings Z back to the start pose
        tvz = self.home_tvz if st == _HOMING else 0.0
        if self.mc and self.has_est and st in _MC_STATES and self.med0 == self.med0 and self.e_med == self.e_med:
            age_s = age_ns * 1e-9
            med_now = self.e_med + self.e_med_vel * age_s
            z_goal = self.z_mc0 + (med_now - self.med0)
            tvz = self.mc_gain * (z_goal - z) + self.e_med_vel
            flags |= CF_MOTION_COMP

        # speed limit (rule 6) and smoothing
        c = env.clamp(tv)
        if c != tv:
            flags |= CF_SPEED_CLAMPED
            self.clamp_count += 1
            tv = c
        c = env.clamp(tvz)
        if c != tvz:
            flags |= CF_SPEED_CLAMPED
            self.clamp_count += 1
            tvz = c
        sm = self.smoother
        if not sm.update(tv, tvz):
            flags |= CF_RUCKIG_FALLBACK
            self.ruckig_errors += 1
            if st != _STOPPING and st != _FAULT and st != _ESTOP:
                self._fault(int(Reason.RUCKIG_ERROR), now_ns, s, False)
        v0 = sm.v0
        v1 = sm.v1
        lim = env.v_limit
        if v0 > lim or v0 < -lim or v1 > lim or v1 < -lim:
            flags |= CF_SPEED_CLAMPED
            self.clamp_count += 1
            v0 = env.clamp(v0)
            v1 = env.clamp(v1)
        st = sup.state
        if self.contacted and s - self.s_contact > -RESET_CLEARANCE_M:
            flags |= CF_IN_TISSUE
        if self.await_arm:
            flags |= CF_AWAIT_ARM
        mv = self._out_mv
        if mv is not None:
            _OUT_STRUCT.pack_into(mv, 0, now_ns, self.cycle, st, sup.reason, v0, v1, sm.a0, sm.a1, 1 if st == _ESTOP else 0,
                                  pump_cmd, dist, rel, tip, age_ns, self.e_seq, flags, refused, travel, tv)
        else:
            out_rec[...] = (now_ns, self.cycle, st, sup.reason, v0, v1, sm.a0, sm.a1, 1 if st == _ESTOP else 0,
                            pump_cmd, dist, rel, tip, age_ns, self.e_seq, flags, refused, travel, tv)
