"""Closed-loop control trials in lockstep (``lockstep.Lockstep``) for the control tests and the latency study:
the simulated eye or a rigid flat one, ``LagAxes``, ``TruthEstimates``, the real controller at the control rate.

``make_trial(cfg, frame_period_s, latency_s, seed)`` / ``rigid_trial(...)`` build a ``ControlTrial``;
``ControlTrial.run()`` returns a ``TrialResult`` and keeps one log row per cycle (``log_cols``).
``python -m retinject.harness.trials --compare`` prints the latency-compensation comparison at 9 Hz and 4 Hz.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field

import numpy as np

from retinject.vocab.estimate import target_layer_z
from retinject.vocab.states import Reason, State
from retinject.rt.scoring import InsertionScore

from .estimates import TruthEstimates
from .eyes import RigidEye
from .lockstep import Lockstep, Observer
from .robots import LagAxes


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


_GUIDED = (int(State.APPROACH), int(State.INSERT), int(State.HOLD), int(State.INJECT))


class ControlRecorder(Observer):
    """The control tests' view of a trial: transitions, arrival, the error at and during the injection, the
    overshoot before it (against ``p``'s true layer, through ``retinject.rt.scoring.InsertionScore``), one log row per cycle."""

    log_cols = ("t", "state", "v", "a", "vz", "tip_z", "target_z", "ilm_z", "rpe_z", "pred_dist", "true_dist", "flags", "s", "reason")

    def __init__(self, p: float) -> None:
        self.p = float(p)
        self.n = 0
        self.record = True

    def begin(self, loop) -> None:
        self.score = InsertionScore(self.p)
        self.rows = np.full((self.n, len(self.log_cols)), np.nan) if self.record else None
        self.k = 0
        self.transitions = []
        self.prev = -1
        self.overshoot = -np.inf
        self.t_target = math.nan
        self.err_inject = math.nan
        self.inj_errs = []
        self.reached = False

    def cycle(self, loop, t_ns, st, gt, new) -> None:
        out = loop.out
        err = self.score.sample(st, gt.tip_xyz_m[2], gt.ilm_z_m, gt.rpe_z_m, gt.thickness_m, gt.rel_depth)
        if st != self.prev:
            self.transitions.append((round(t_ns * 1e-9, 4), State(st).name, Reason(int(out["reason"])).name))
            if st == State.HOLD and not self.reached:
                self.reached = True
                self.t_target = t_ns * 1e-9
            if st == State.INJECT:
                self.err_inject = err
            self.prev = st
        if st in _GUIDED:
            self.overshoot = max(self.overshoot, err)
        if st == State.INJECT:
            self.inj_errs.append(err)
        k = self.k
        if self.rows is not None and k < self.n:
            self.rows[k] = (t_ns * 1e-9, st, out["v_insert_m_s"], out["a_insert_m_s2"], out["v_z_m_s"], gt.tip_xyz_m[2],
                            target_layer_z(gt.ilm_z_m, gt.thickness_m, self.p), gt.ilm_z_m, gt.rpe_z_m, out["pred_dist_m"], -err, out["flags"],
                            loop.fb["s_m"], out["reason"])
        self.k = k + 1


class ControlTrial(Lockstep):
    """A ``Lockstep`` with a ``ControlRecorder``: ``begin(max_s, record)`` / ``cycle`` / ``run_until`` /
    ``finish() -> TrialResult`` (``log`` then holds the rows), or ``run()``."""

    log_cols = ControlRecorder.log_cols

    def __init__(self, cfg, eye, robot, estimates, **kw) -> None:
        self.recorder = ControlRecorder(cfg.control.target_p)
        super().__init__(cfg, eye, robot, estimates, observers=[self.recorder, *kw.pop("observers", ())], **kw)
        self.est = self.est_rec
        self.log: np.ndarray | None = None

    def begin(self, max_s: float = 40.0, record: bool = True) -> None:
        self._n = int(max_s * self.controller.rate_hz) + 1
        self.recorder.n = self._n
        self.recorder.record = record
        super().begin()

    def finish(self) -> TrialResult:
        rc, out = self.recorder, self.out
        if rc.rows is not None:
            self.log = rc.rows[: min(rc.k, rc.n)]
        ie = np.asarray(rc.inj_errs)
        sc = rc.score
        return TrialResult(
            final_state=State(int(out["state"])).name, final_reason=Reason(int(out["reason"])).name,
            reached=rc.reached, injected=sc.injected,
            err_at_inject_um=rc.err_inject * 1e6,
            err_mean_inject_um=float(ie.mean() * 1e6) if ie.size else math.nan,
            err_abs_mean_inject_um=float(np.abs(ie).mean() * 1e6) if ie.size else math.nan,
            overshoot_um=float(rc.overshoot * 1e6), max_rel_depth=float(sc.max_rel), past_rpe=bool(sc.rpe_breach),
            t_target_s=rc.t_target, duration_s=self.clock.now_ns() * 1e-9, transitions=rc.transitions)

    def run(self, max_s: float = 40.0, until_state: int = State.DONE, record: bool = True) -> TrialResult:
        """A whole trial: until ``until_state`` (or DONE/FAULT/ESTOP/STOPPED) or ``max_s`` of simulated time."""
        self.begin(max_s, record)
        stop = {int(until_state), int(State.DONE), int(State.FAULT), int(State.ESTOP), int(State.STOPPED)}
        self.loop(self._n, stop)
        return self.finish()


def make_trial(cfg, frame_period_s: float = 0.115, latency_s=(0.020, 0.040), seed: int = 0, eye=None,
               noise_m=(3e-6, 4e-6, 6e-6), dropout: float = 0.0) -> ControlTrial:
    """The default closed loop: the simulated eye (``retinject.drivers.sim.tissue``), LagAxes, TruthEstimates."""
    from retinject.drivers.sim.tissue import EyeParams, Tissue

    geom = cfg.scan_geometry()
    if eye is None:
        eye = EyeParams.sample(np.random.default_rng(seed)) if cfg.sim.randomize_eye else EyeParams.default()
    tissue = Tissue(eye, geom, angle_deg=cfg.robot.insertion_angle_deg)
    est = TruthEstimates(geom, cfg.control.target_p, frame_period_s, latency_s, noise_m, dropout, seed, motion_cfg=cfg)
    return ControlTrial(cfg, tissue, LagAxes(cfg), est, frame_period_s=frame_period_s)


def rigid_trial(cfg, frame_period_s: float = 0.115, latency_s=(0.020, 0.040), seed: int = 0, offset_m=0.0,
                noise_m=(1e-6, 1e-6, 1e-6), **eye) -> ControlTrial:
    """A closed loop on the rigid flat eye (``RigidEye``): fast, deterministic, for control tests."""
    geom = cfg.scan_geometry()
    tissue = RigidEye(geom, offset_m=offset_m, **eye)
    est = TruthEstimates(geom, cfg.control.target_p, frame_period_s, latency_s, noise_m, 0.0, seed, motion_cfg=cfg)
    return ControlTrial(cfg, tissue, LagAxes(cfg), est, frame_period_s=frame_period_s)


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
    ap = argparse.ArgumentParser(prog="python -m retinject.harness.trials", description=__doc__.splitlines()[0])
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
        print(f"retinject.harness.trials: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(r.as_dict()))
    else:
        for k, v in r.as_dict().items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
