"""Lockstep closed-loop simulation for evaluating control: SimClock, the simulated eye, an estimate source,
simple axis dynamics, the pump, and the real ``Controller`` at the control rate.

Every part is a pluggable object, so the experiments can swap in the renderer + perception and the
simulated CiA 402 drives:

* robot: ``reset(tip0_xyz_m)``, ``command(v_insert_m_s, v_z_m_s, quick_stop)``, ``step(dt_s)``,
  ``fill_feedback(fb_rec, t_ns)``, ``tip_xyz()`` -> (3,) m.  ``LagAxes`` here: a Cartesian 3-axis stage
  through ``rt.kinematics`` with a first-order velocity lag and an acceleration limit per axis.
* estimates: ``reset()``, ``poll(t_ns, tissue, est_rec) -> bool`` (True when a new record was
  published into ``est_rec`` this cycle). ``TruthEstimates`` here: the tissue's ground truth sampled at
  each frame's acquisition mid-point, with noise, published ``latency`` later (a renderer + perception
  source would render at acquisition and run ``rt.perception`` instead).
* pump: ``PumpService`` from ``drivers.pump`` over the simulated pump on the same SimClock.

``python -m rt.closed_loop --compare`` prints the latency-compensation comparison at 9 Hz and 4 Hz.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field

import numpy as np

from retinject.vocab.clock import SimClock
from rt.control.controller import Controller
from retinject.vocab.records import empty_command, empty_feedback
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, F_TIP_ABOVE_ILM, empty_estimate
from rt.kinematics import Kinematics
from retinject.vocab.states import Reason, State


class LagAxes:
    """Cartesian stage: axis velocity follows its set-point with time constant ``tau_s`` and at most
    ``a_lim`` m/s^2; tip = tip0 + axis positions. Feedback is (s, z) via the kinematics' inverse."""

    def __init__(self, cfg, tau_s: float = 0.008, a_lim: float = 20e-3) -> None:
        self.kin = Kinematics.from_config(cfg)
        if self.kin.n_axes != 3:
            raise ValueError("LagAxes simulates a Cartesian 3-axis stage (robot.kinematics with 3 rows)")
        self.tau = float(tau_s)
        self.a_lim = float(a_lim)
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self._sp = np.zeros(3)
        self.tip0 = np.zeros(3)
        self.quick_stopped = False
        self.ok = True  # False: the drives report a fault (tests)
        self.fault_reason = 0  # Reason reported with ok False
        self.overruns = 0  # reported as overruns_1s (tests)

    def reset(self, tip0_xyz_m) -> None:
        self.tip0 = np.asarray(tip0_xyz_m, dtype=np.float64).copy()
        self.pos[:] = 0.0
        self.vel[:] = 0.0
        self._sp[:] = 0.0
        self.quick_stopped = False

    def command(self, v_insert: float, v_z: float, quick_stop: bool) -> None:
        if quick_stop:
            self.quick_stopped = True
        if self.quick_stopped:
            self._sp[:] = 0.0
        else:
            self.kin.axis_velocity(v_insert, v_z, self._sp)

    def step(self, dt_s: float) -> None:
        a = (self._sp - self.vel) / max(self.tau, dt_s)
        a_lim = self.a_lim * (5.0 if self.quick_stopped else 1.0)
        np.clip(a, -a_lim, a_lim, out=a)
        v_new = self.vel + a * dt_s
        self.pos += 0.5 * (self.vel + v_new) * dt_s
        self.vel[:] = v_new

    def tip_xyz(self) -> np.ndarray:
        return self.tip0 + self.pos

    def fill_feedback(self, fb, t_ns: int) -> None:
        s, z = self.kin.insertion_of_axes(self.pos)
        vs, vz = self.kin.insertion_of_axes(self.vel)
        fb["t_ns"] = t_ns
        fb["s_m"] = s
        fb["v_s_m_s"] = vs
        fb["z_m"] = z
        fb["v_z_m_s"] = vz
        fb["drives_ok"] = 1 if self.ok else 0
        fb["drive_reason"] = 0 if self.ok else int(self.fault_reason)
        fb["overruns_1s"] = int(self.overruns)


class TruthEstimates:
    """Estimates from the tissue's ground truth: one frame per ``frame_period_s``, sampled at the
    acquisition mid-point, published after a latency drawn uniformly from ``latency_s`` (s), with Gaussian
    noise (std, m) on the tip, ILM and RPE depths; ``dropout`` is the probability that a frame is published
    invalid (no needle found). With ``motion_cfg`` (a Config) the records also carry the retina motion model
    (``rt.motion.MotionEstimator`` fed with the eye's true axial offset at the slice times already acquired
    when the frame is sampled, plus the ILM noise)."""

    def __init__(self, geom, target_p: float, frame_period_s: float = 0.115, latency_s=(0.020, 0.040),
                 noise_m=(3e-6, 4e-6, 6e-6), dropout: float = 0.0, seed: int = 0, motion_cfg=None) -> None:
        if not (frame_period_s > 0 and 0 <= latency_s[0] <= latency_s[1]):
            raise ValueError(f"bad frame period {frame_period_s!r} s or latency range {latency_s!r} s")
        self.geom = geom
        self.p = float(target_p)
        self.T_ns = int(round(frame_period_s * 1e9))
        self.latency = tuple(float(x) for x in latency_s)
        self.noise = tuple(float(x) for x in noise_m)
        self.dropout = float(dropout)
        self.seed = int(seed)
        self.enabled = True  # False: nothing is published any more (perception stalled; tests)
        self.tip_bias_m = 0.0  # added to the estimated tip depth (a wrong estimate; tests)
        self.drop_frames: set = set()  # frame numbers published invalid (tests)
        self.low_conf: dict = {}  # confidence field -> value published instead (tests: a low-confidence tip/layer)
        self.low_conf_frames: set | None = None  # frame numbers it applies to (None: every frame)
        self.motion_blind = False  # True: frames carry no motion measurement (the model coasts; tests)
        self._ilm = np.zeros((geom.n_slices, geom.n_ascans))
        self._rpe = np.zeros((geom.n_slices, geom.n_ascans))
        self.motion = None
        if motion_cfg is not None:
            from rt.motion import MotionEstimator

            self.motion = MotionEstimator(motion_cfg, geom)
            self._moff = np.full(geom.n_slices, np.nan)
        self.reset()

    def reset(self) -> None:
        if self.motion is not None:
            self.motion.reset()
        self.rng = np.random.default_rng(self.seed)
        self._mrng = np.random.default_rng([self.seed, 0x307])  # motion noise: the other draws stay as they were
        self.seq = 0
        self.next_acq_ns = self.T_ns // 2
        self.pending: list[tuple[int, np.ndarray]] = []  # (publish time, record)
        self.published = 0

    def poll(self, t_ns: int, tissue, est_rec) -> bool:
        if not self.enabled:
            return False
        if t_ns >= self.next_acq_ns:
            self.pending.append((self.next_acq_ns + int(self.rng.uniform(*self.latency) * 1e9), self._sample(tissue, self.next_acq_ns)))
            self.next_acq_ns += self.T_ns
        if self.pending and t_ns >= self.pending[0][0]:
            t_pub, rec = self.pending.pop(0)
            rec["t_pub_ns"] = t_ns
            est_rec[()] = rec
            self.published += 1
            return True
        return False

    def _sample(self, tissue, t_acq_ns: int) -> np.ndarray:
        gt = tissue.ground_truth()
        r = empty_estimate()
        self.seq += 1
        r["frame_seq"] = self.seq
        r["t_acq_ns"] = t_acq_ns
        mo = self.motion
        if mo is not None and hasattr(tissue, "eye_motion"):
            ns = self.geom.n_slices
            dts = mo.acq_s / ns
            for s in range(ns):
                ts = t_acq_ns + int(round((s - 0.5 * (ns - 1)) * dts * 1e9))
                ok = ts <= t_acq_ns and not self.motion_blind
                self._moff[s] = (tissue.eye_motion(ts * 1e-9) + self._mrng.normal(0, self.noise[1])) if ok else np.nan
            mo.ingest(self._moff, t_acq_ns, r)
        if (self.dropout and self.rng.random() < self.dropout) or self.seq in self.drop_frames:
            r["flags"] = 0
            r["confidence"] = 0.0
            return r
        n_tip, n_ilm, n_rpe = self.noise
        tip = gt.tip_xyz_m[2] + self.rng.normal(0, n_tip) + self.tip_bias_m
        ilm = gt.ilm_z_m + self.rng.normal(0, n_ilm)
        rpe = gt.rpe_z_m + self.rng.normal(0, n_rpe)
        th = rpe - ilm
        ax = self.geom.spacing.axial_m
        tissue.layer_rows(self._ilm, self._rpe)
        med = float(np.median(self._ilm)) * ax
        rel = (tip - ilm) / th
        flags = F_NEEDLE_FOUND | F_LAYERS_FOUND | (F_TIP_ABOVE_ILM if rel < 0 else 0)
        tgt = ilm + self.p * th
        r["flags"] = flags
        r["tip_slice"] = gt.tip_slice
        r["tip_ascan"] = gt.tip_ascan
        r["tip_row"] = tip / ax
        r["ilm_row"] = ilm / ax
        r["rpe_row"] = rpe / ax
        r["tip_z_m"] = tip
        r["ilm_z_m"] = ilm
        r["rpe_z_m"] = rpe
        r["thickness_m"] = th
        r["rel_depth"] = rel
        r["target_p"] = self.p
        r["target_z_m"] = tgt
        r["dist_m"] = tgt - tip
        r["ilm_median_z_m"] = med
        r["ilm_conf_m"] = 0.0
        r["rpe_conf_m"] = 0.0
        r["confidence"] = 0.95
        r["tip_conf"] = r["ilm_conf"] = r["rpe_conf"] = 0.983  # (their product is the overall 0.95)
        if self.low_conf and (self.low_conf_frames is None or self.seq in self.low_conf_frames):
            for k, v in self.low_conf.items():
                r[k] = v
        return r


@dataclass
class TrialResult:
    """Summary of one simulated insertion (lengths in um, times in s)."""

    final_state: str
    final_reason: str
    reached: bool  # entered HOLD on the target
    injected: bool
    err_at_inject_um: float  # tip - L_target (true, axial) when the injection started (+ = too deep)
    err_mean_inject_um: float  # mean of that error over the injection
    err_abs_mean_inject_um: float
    overshoot_um: float  # largest tip - L_target (true) before the injection ended (+ = past the layer)
    max_rel_depth: float
    past_rpe: bool
    t_target_s: float
    duration_s: float
    transitions: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


class ClosedLoop:
    """Lockstep loop: each control period: pump service (every ``pump_period_s``), tissue advance,
    estimate poll, controller step, robot step; the SimClock advances by exactly one period.

    ``run()`` does a whole trial; ``begin()`` / ``cycle(op_cmd)`` / ``finish()`` let tests drive it step by
    step and send operator commands. ``log`` (after ``finish``) holds one row per cycle (``log_cols``)."""

    log_cols = ("t", "state", "v", "a", "vz", "tip_z", "target_z", "ilm_z", "rpe_z", "pred_dist", "true_dist", "flags", "s", "reason")

    def __init__(self, cfg, tissue, robot, estimates, controller: Controller | None = None,
                 pump=None, pump_period_s: float = 0.02, frame_period_s: float | None = None) -> None:
        self.cfg = cfg
        self.tissue = tissue
        self.robot = robot
        self.estimates = estimates
        fp = frame_period_s if frame_period_s is not None else getattr(estimates, "T_ns", cfg.sim.frame_period * 1e9) * 1e-9
        self.controller = controller if controller is not None else Controller(cfg, frame_period_s=fp)
        self.clock = SimClock(0)
        if pump is None:
            from drivers.pump import PumpService, SimPumpDevice, SimPumpSerial, SyringePump

            self.pump_device = SimPumpDevice(now_s=lambda: self.clock.now_ns() * 1e-9)
            p = cfg.pump
            pump = PumpService(SyringePump(SimPumpSerial(self.pump_device), p.address, p.timeout_s),
                               p.syringe_diameter_mm, p.rate_ul_min, p.volume_ul)
        self.pump = pump
        self.pump_period_ns = int(pump_period_s * 1e9)
        self.est = empty_estimate()
        self.fb = empty_feedback()
        self.out = empty_command()
        self.p = cfg.control.target_p
        self.log: np.ndarray | None = None

    def begin(self, max_s: float = 40.0, record: bool = True) -> None:
        ctl, rob, tis = self.controller, self.robot, self.tissue
        self.clock = SimClock(0)  # the simulated pump reads self.clock through a closure
        rob.reset(tis.tip0_xyz_m)
        tis.reset()
        self.estimates.reset()
        self.est[()] = empty_estimate()
        self.out[()] = empty_command()
        ctl.reset(0)
        self.pump.configure()
        self._pump = (self.pump.state, 0.0)
        self._next_pump = 0
        self._n = int(max_s * ctl.rate_hz) + 1
        self._rows = np.full((self._n, len(self.log_cols)), np.nan) if record else None
        self._k = 0
        self._transitions = []
        self._prev_state = -1
        self._overshoot = -np.inf
        self._max_rel = -np.inf
        self._past_rpe = False
        self._t_target = math.nan
        self._err_inject = math.nan
        self._inj_errs = []
        self._reached = self._injected = False
        self.gt = None

    def cycle(self, op_cmd: int = 0, op_reason: int = 0) -> int:
        """One control period; returns the supervisor state after it. ``op_reason``: a STOP's ``Reason``."""
        ctl, rob, tis, fb, out = self.controller, self.robot, self.tissue, self.fb, self.out
        t_ns = self.clock.now_ns()
        if t_ns >= self._next_pump:
            self._pump = self.pump.service(int(out["pump_cmd"]))
            self._next_pump += self.pump_period_ns
        tis.advance(t_ns * 1e-9, rob.tip_xyz())
        self.gt = gt = tis.ground_truth()
        self.estimates.poll(t_ns, tis, self.est)
        rob.fill_feedback(fb, t_ns)
        fb["pump_state"] = int(self._pump[0])
        fb["pump_volume_ul"] = self._pump[1]
        ctl.step(t_ns, self.est, fb, int(op_cmd), out, int(op_reason))
        st = int(out["state"])
        L = gt.ilm_z_m + self.p * gt.thickness_m
        err = gt.tip_xyz_m[2] - L
        if st != self._prev_state:
            self._transitions.append((round(t_ns * 1e-9, 4), State(st).name, Reason(int(out["reason"])).name))
            if st == State.HOLD and not self._reached:
                self._reached = True
                self._t_target = t_ns * 1e-9
            if st == State.INJECT:
                self._err_inject = err
            self._prev_state = st
        if st in (State.APPROACH, State.INSERT, State.HOLD, State.INJECT):
            self._overshoot = max(self._overshoot, err)
        if st == State.INJECT:
            self._inj_errs.append(err)
        if st == State.INJECTED:
            self._injected = True
        self._max_rel = max(self._max_rel, gt.rel_depth)
        self._past_rpe = self._past_rpe or gt.tip_xyz_m[2] >= gt.rpe_z_m
        k = self._k
        if self._rows is not None and k < self._n:
            self._rows[k] = (t_ns * 1e-9, st, out["v_insert_m_s"], out["a_insert_m_s2"], out["v_z_m_s"], gt.tip_xyz_m[2], L,
                             gt.ilm_z_m, gt.rpe_z_m, out["pred_dist_m"], -err, out["flags"], fb["s_m"], out["reason"])
        self._k = k + 1
        rob.command(float(out["v_insert_m_s"]), float(out["v_z_m_s"]), bool(out["quick_stop"]))
        rob.step(ctl.dt)
        self.clock.advance(ctl.dt_ns)
        return st

    def run_until(self, states, max_s: float = 40.0) -> int:
        """Cycle until the state is one of ``states`` (or ``max_s`` of simulated time passed)."""
        states = {int(s) for s in (states if hasattr(states, "__iter__") else (states,))}
        end = self.clock.now_ns() + int(max_s * 1e9)
        st = int(self.out["state"])
        while st not in states and self.clock.now_ns() < end:
            st = self.cycle()
        return st

    def finish(self) -> TrialResult:
        out = self.out
        if self._rows is not None:
            self.log = self._rows[: min(self._k, self._n)]
        ie = np.asarray(self._inj_errs)
        return TrialResult(
            final_state=State(int(out["state"])).name, final_reason=Reason(int(out["reason"])).name,
            reached=self._reached, injected=self._injected,
            err_at_inject_um=self._err_inject * 1e6,
            err_mean_inject_um=float(ie.mean() * 1e6) if ie.size else math.nan,
            err_abs_mean_inject_um=float(np.abs(ie).mean() * 1e6) if ie.size else math.nan,
            overshoot_um=float(self._overshoot * 1e6), max_rel_depth=float(self._max_rel), past_rpe=bool(self._past_rpe),
            t_target_s=self._t_target, duration_s=self.clock.now_ns() * 1e-9, transitions=self._transitions)

    def run(self, max_s: float = 40.0, until_state: int = State.DONE, record: bool = True) -> TrialResult:
        """A whole trial: until ``until_state`` (or DONE/FAULT/ESTOP/STOPPED) or ``max_s`` of simulated time."""
        self.begin(max_s, record)
        stop = {int(until_state), int(State.DONE), int(State.FAULT), int(State.ESTOP), int(State.STOPPED)}
        for _ in range(self._n):
            if self.cycle() in stop:
                break
        return self.finish()


class RigidEye:
    """A stand-in for ``drivers.sim.tissue.Tissue`` with flat, rigid layers (no dent, no puncture):
    ILM at ``ilm_z_m + offset(t)``, RPE ``thickness_m`` below. ``offset_m`` (a float or a function of t in s)
    moves both layers, for envelope and hold tests. Same duck interface as Tissue."""

    def __init__(self, geom, ilm_z_m: float = 0.6e-3, thickness_m: float = 0.49e-3, start_height_m: float = 0.2e-3,
                 offset_m=0.0) -> None:
        self.geom = geom
        self.ilm0 = float(ilm_z_m)
        self.thick = float(thickness_m)
        x0 = 0.42 * geom.n_ascans * geom.spacing.lateral_m
        self.tip0_xyz_m = np.array([x0, 0.0, self.ilm0 - start_height_m])
        self.offset_m = offset_m
        self.reset()

    def reset(self) -> None:
        self.t_s = 0.0
        self.tip = self.tip0_xyz_m.copy()

    def _off(self) -> float:
        return self.eye_motion(self.t_s)

    def eye_motion(self, t_s: float) -> float:
        """Axial offset of both layers at ``t_s`` (m)."""
        o = self.offset_m
        return float(o(t_s)) if callable(o) else float(o)

    def advance(self, t_s: float, tip_xyz_m) -> None:
        self.t_s = float(t_s)
        self.tip = np.asarray(tip_xyz_m, dtype=np.float64).copy()

    def layer_rows(self, ilm_out, rpe_out) -> None:
        ax = self.geom.spacing.axial_m
        o = self._off()
        ilm_out[...] = (self.ilm0 + o) / ax
        rpe_out[...] = (self.ilm0 + o + self.thick) / ax

    def ground_truth(self):
        from types import SimpleNamespace

        ilm = self.ilm0 + self._off()
        rpe = ilm + self.thick
        z = float(self.tip[2])
        return SimpleNamespace(t_s=self.t_s, tip_xyz_m=tuple(float(v) for v in self.tip), tip_slice=2,
                               tip_ascan=float(self.tip[0]) / self.geom.spacing.lateral_m, ilm_z_m=ilm, rpe_z_m=rpe,
                               thickness_m=self.thick, rel_depth=(z - ilm) / self.thick, punctured=z > ilm)


def make_trial(cfg, frame_period_s: float = 0.115, latency_s=(0.020, 0.040), seed: int = 0, eye=None,
               noise_m=(3e-6, 4e-6, 6e-6), dropout: float = 0.0) -> ClosedLoop:
    """The default closed loop: the simulated eye (``drivers.sim.tissue``), LagAxes, TruthEstimates."""
    from drivers.sim.tissue import EyeParams, Tissue

    geom = cfg.scan_geometry()
    if eye is None:
        eye = EyeParams.sample(np.random.default_rng(seed)) if cfg.sim.randomize_eye else EyeParams.default()
    tissue = Tissue(eye, geom, angle_deg=cfg.robot.insertion_angle_deg)
    est = TruthEstimates(geom, cfg.control.target_p, frame_period_s, latency_s, noise_m, dropout, seed, motion_cfg=cfg)
    return ClosedLoop(cfg, tissue, LagAxes(cfg), est, frame_period_s=frame_period_s)


def rigid_trial(cfg, frame_period_s: float = 0.115, latency_s=(0.020, 0.040), seed: int = 0, offset_m=0.0,
                noise_m=(1e-6, 1e-6, 1e-6), **eye) -> ClosedLoop:
    """A closed loop on the rigid flat eye (``RigidEye``): fast, deterministic, for control tests."""
    geom = cfg.scan_geometry()
    tissue = RigidEye(geom, offset_m=offset_m, **eye)
    est = TruthEstimates(geom, cfg.control.target_p, frame_period_s, latency_s, noise_m, 0.0, seed, motion_cfg=cfg)
    return ClosedLoop(cfg, tissue, LagAxes(cfg), est, frame_period_s=frame_period_s)


def sim_config(overrides: dict | None = None):
    """Defaults for an unattended simulated insertion (auto start and retract) plus ``overrides``."""
    from retinject.config import load_config

    o = {"control.auto_start": True, "control.auto_retract": True}
    o.update(overrides or {})
    return load_config().with_overrides(o)


LATENCY_MODELS = {
    # acquisition mid-point -> publication (s) as a function of the frame period T
    "fast": lambda T: (0.020, 0.040),  # a fast perception right after the frame (the default)
    "pipeline": lambda T: (T / 2 + 0.047, T / 2 + 0.087),  # rest of the acquisition + the paper's 67 ms +/- 20 ms
}


def compare(periods=(0.115, 0.25), ps=(0.4, 0.6), vmaxs=(0.3, 0.4), seeds=(0, 1, 2), hold: bool = True,
            latencies=("fast", "pipeline"), out=sys.stdout) -> dict:
    """Latency compensation on vs off over the paper's p and v_max, at each frame period and latency
    model; prints a table (axial error to the layer when the injection starts, mean |error| during the
    injection, overshoot past the layer before it, um; + = too deep) and returns rows and a summary."""
    rows = []
    for lat in latencies:
        for T in periods:
            for lc in (True, False):
                for p in ps:
                    for vm in vmaxs:
                        for seed in seeds:
                            o = {"control.latency_compensation": lc, "control.target_p": p, "control.v_max_mm_s": vm,
                                 "sim.randomize_eye": seed > 0, "pump.volume_ul": 20.0}  # 1.2 s injection: faster
                            if not hold:
                                o["control.hold_gain"] = 0.0
                            cfg = sim_config(o)
                            r = make_trial(cfg, T, LATENCY_MODELS[lat](T), seed=seed).run(
                                max_s=40.0, until_state=State.INJECTED, record=False)
                            d = {k: v for k, v in r.as_dict().items() if k != "transitions"}
                            rows.append(dict(latency=lat, period_s=T, latcomp=lc, p=p, v_max=vm, seed=seed, **d))
    summary = {}
    print(f"{'latency':>9} {'rate':>6} {'latcomp':>7} {'n':>3} {'err at inject um (|.| mean +/- std)':>36} "
          f"{'|err| inject um':>15} {'overshoot um mean (max)':>24} {'past RPE':>8} {'injected':>8}", file=out)
    for lat in latencies:
        for T in periods:
            for lc in (True, False):
                sel = [r for r in rows if r["period_s"] == T and r["latcomp"] == lc and r["latency"] == lat]
                e0 = np.array([abs(r["err_at_inject_um"]) for r in sel])
                ei = np.array([r["err_abs_mean_inject_um"] for r in sel])
                ov = np.array([r["overshoot_um"] for r in sel])
                key = f"{lat}_{1 / T:.1f}Hz_{'on' if lc else 'off'}"
                ok = np.isfinite(e0)
                s = summary[key] = dict(
                    n=len(sel), err_at_inject_um_mean=float(e0[ok].mean()) if ok.any() else math.nan,
                    err_at_inject_um_std=float(e0[ok].std()) if ok.any() else math.nan,
                    err_inject_abs_mean_um=float(ei[np.isfinite(ei)].mean()) if np.isfinite(ei).any() else math.nan,
                    overshoot_um_mean=float(ov.mean()), overshoot_um_max=float(ov.max()),
                    past_rpe=int(sum(r["past_rpe"] for r in sel)), reached=int(sum(r["reached"] for r in sel)),
                    injected=int(sum(r["injected"] for r in sel)))
                print(f"{lat:>9} {1 / T:5.1f}Hz {'on' if lc else 'off':>7} {len(sel):>3} "
                      f"{s['err_at_inject_um_mean']:27.1f} +/- {s['err_at_inject_um_std']:4.1f} {s['err_inject_abs_mean_um']:15.1f} "
                      f"{s['overshoot_um_mean']:15.1f} ({s['overshoot_um_max']:5.1f}) {s['past_rpe']:>8} {s['injected']:>5}/{len(sel)}", file=out)
    return {"rows": rows, "summary": summary}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rt.closed_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--compare", action="store_true", help="latency compensation on/off at 9 Hz and 4 Hz")
    ap.add_argument("--no-hold", action="store_true", help="compare the bare eq. 3 stop (no hold corrections)")
    ap.add_argument("--seeds", type=int, default=3, help="eyes per setting (seed 0 = the default eye)")
    ap.add_argument("--period-ms", type=float, default=115.0, help="frame period of a single run")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="configuration override")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    a = ap.parse_args(argv)
    from retinject.config import ConfigError, parse_override

    try:
        if a.seeds < 1 or not (10.0 <= a.period_ms <= 2000.0):
            raise ConfigError("--seeds must be >= 1 and --period-ms within 10..2000")
        if a.compare:
            res = compare(seeds=tuple(range(a.seeds)), hold=not a.no_hold)
            if a.json:
                print(json.dumps(res["summary"]))
            return 0
        cfg = sim_config(dict(parse_override(s) for s in a.set))
        r = make_trial(cfg, a.period_ms * 1e-3, seed=cfg.sim.seed).run()
    except ConfigError as e:
        print(f"rt.closed_loop: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(r.as_dict()))
    else:
        for k, v in r.as_dict().items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
