"""``retinject experiment motion --sweep``: the closed-loop ratio of residual to disturbance amplitude of the
motion compensation over frequency.

Per point (frequency f, amplitude A): an eye moving axially as ``A sin(2 pi f t + phase)`` (nothing else), the
insertion started once the motion model is ready and paused at once (PAUSED holds the insertion axis; the
compensation keeps running), the daemon's control, perception and simulated drives in lockstep
(``retinject.experiments.lockstep``). After the model has had ``1.5 / f + 2`` s (and at least the warm-up) to
acquire the frequency, over ``max(8, 2 / f)`` s: the residual ``r(t)`` = the needle's axial motion that is not
insertion (tip z minus travel * sin a) minus the eye's motion, i.e. the change of the needle-to-ILM axial
distance. Reported: ``ratio_rms`` = RMS(r) / RMS(eye) (both about their means: everything the compensation
leaves or adds) and ``ratio_f`` = amplitude of r's least-squares sinusoid at f / A. Targets (issue 21):
<= 1 everywhere, <= 0.2 below 0.5 Hz.

Writes ``sweep.csv``, ``sweep.json`` and ``sweep.png`` (when matplotlib is installed) into the output folder.
"""
from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import math
import time
from pathlib import Path

import numpy as np

DEFAULT_FREQS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.2, 1.6, 2.0, 2.5, 3.0)
DEFAULT_AMPS_UM = (10.0, 50.0)


def sweep_point(f_hz: float, amp_um: float, seed: int = 0, labels: str = "auto", estimates: str = "perception",
                robot: str = "can", overrides: dict | None = None) -> dict:
    """One point of the sweep (see the module docstring); lengths in um."""
    from retinject.drivers.sim.eye_motion import EyeMotion, MotionParams
    from retinject.drivers.sim.tissue import Tissue
    from retinject.drivers.sim.world import SimWorld
    from retinject.harness import CanRobot, LagAxes, Lockstep, RobotError, TruthEstimates
    from retinject.vocab.states import State

    from .lockstep import PerceptionEstimates, TrialError, TrialSpec, _perception, resolve_labels, trial_config

    if not (0.0 < f_hz <= 20.0 and 0.0 < amp_um <= 500.0):
        raise TrialError(f"sweep point {f_hz} Hz, {amp_um} um: use 0 < f <= 20 Hz, 0 < A <= 500 um")
    wall0 = time.perf_counter()
    o = {"control.motion_compensation": True, "control.auto_start": True, "control.auto_retract": False}
    o.update(overrides or {})
    cfg = trial_config(TrialSpec(seed=int(seed), overrides=o))
    world = SimWorld(cfg, seed=int(seed))
    motion = EyeMotion(MotionParams(breathing_amp_m=amp_um * 1e-6, breathing_hz=f_hz, breathing_phase_rad=0.7))
    world.tissue.motion = motion
    world.motion = motion
    geom = world.geom
    tissue = Tissue(world.params, geom, angle_deg=cfg.robot.insertion_angle_deg)
    tissue.motion = motion
    T = world.frame_period_ns * 1e-9
    if estimates == "perception":
        labels = resolve_labels(cfg, labels)
        est = PerceptionEstimates(world, _perception(cfg, labels), labels=labels, processing_s=0.05, keep_errors=False)
    elif estimates == "truth":
        # ground truth with 1 um of noise on the layers (what the perception's per-slice motion measurement shows)
        est = TruthEstimates(geom, cfg.control.target_p, T, (0.5 * T + 0.05,) * 2, noise_m=(3e-6, 1e-6, 3e-6),
                             seed=int(seed), motion_cfg=cfg)
        labels = "none"
    else:
        raise TrialError(f"estimates={estimates!r}: use 'perception' or 'truth'")
    try:
        rob = CanRobot(cfg) if robot == "can" else LagAxes(cfg)
    except RobotError as e:
        raise TrialError(str(e)) from None
    sweep = _SweepHooks(motion, tissue.tip0_xyz_m, float(cfg.motion.warmup_s), f_hz, cfg.robot.insertion_angle_deg)
    loop = Lockstep(cfg, tissue, rob, est, hooks=sweep)
    try:
        loop.begin()
        loop.loop(int((sweep.settle + sweep.window + 30.0) / (loop.controller.dt_ns * 1e-9)))
    finally:
        rob.close()
    st, out = loop.state, loop.out
    res_t, res_r, res_m, t_pause = sweep.res_t, sweep.res_r, sweep.res_m, sweep.t_pause
    from retinject.vocab.states import Reason

    row = {"f_hz": float(f_hz), "amp_um": float(amp_um), "seed": int(seed), "labels": labels, "robot": robot,
           "final_state": State(st).name, "final_reason": Reason(int(out["reason"])).name,
           "ok": bool(res_r) and st == int(State.PAUSED), "t_pause_s": t_pause,
           "window_s": (res_t[-1] - res_t[0]) if res_t else 0.0}
    if res_r:
        tt, r, m = np.asarray(res_t), np.asarray(res_r), np.asarray(res_m)
        rc, mc = r - r.mean(), m - m.mean()
        row["residual_rms_um"] = float(np.sqrt(np.mean(rc ** 2)) * 1e6)
        row["residual_max_um"] = float(np.abs(rc).max() * 1e6)
        row["disturbance_rms_um"] = float(np.sqrt(np.mean(mc ** 2)) * 1e6)
        row["ratio_rms"] = row["residual_rms_um"] / row["disturbance_rms_um"] if row["disturbance_rms_um"] > 0 else None
        w = 2 * math.pi * f_hz
        X = np.column_stack([np.ones_like(tt), tt - tt.mean(), np.cos(w * tt), np.sin(w * tt)])
        cr = np.linalg.lstsq(X, r, rcond=None)[0]
        cm = np.linalg.lstsq(X, m, rcond=None)[0]
        row["ratio_f"] = float(math.hypot(cr[2], cr[3]) / max(math.hypot(cm[2], cm[3]), 1e-12))
    row["wall_s"] = time.perf_counter() - wall0
    return row


def _point(args) -> dict:
    f, a, kw = args
    try:
        return sweep_point(f, a, **kw)
    except Exception as e:  # reported per point; the sweep goes on
        return {"f_hz": f, "amp_um": a, "ok": False, "error": f"{type(e).__name__}: {e}"}


def sweep(freqs=DEFAULT_FREQS, amps_um=DEFAULT_AMPS_UM, workers: int = 1, progress=None, **kw) -> list[dict]:
    """Every (f, A) point; rows in (A, f) order."""
    jobs = [(float(f), float(a), kw) for a in amps_um for f in freqs]
    rows: list = [None] * len(jobs)
    if workers <= 1:
        for i, j in enumerate(jobs):
            rows[i] = _point(j)
            if progress:
                progress(i + 1, len(jobs), rows[i])
        return rows
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(_point, j): i for i, j in enumerate(jobs)}
        done = 0
        for fu in cf.as_completed(futs):
            i = futs[fu]
            rows[i] = fu.result()
            done += 1
            if progress:
                progress(done, len(jobs), rows[i])
    return rows


def verdict(rows: list[dict]) -> dict:
    """The issue's targets on the sweep: ratio <= 1 everywhere, <= 0.2 below 0.5 Hz (RMS ratio)."""
    ok = [r for r in rows if r.get("ok") and r.get("ratio_rms") is not None]
    worst = max((r["ratio_rms"] for r in ok), default=None)
    low = [r["ratio_rms"] for r in ok if r["f_hz"] < 0.5]
    return {"points": len(rows), "measured": len(ok), "worst_ratio": worst,
            "worst_ratio_below_0.5hz": max(low) if low else None,
            "never_amplifies": bool(ok) and len(ok) == len(rows) and worst <= 1.0,
            "below_0.5hz_within_0.2": bool(low) and max(low) <= 0.2}


def table(rows: list[dict]) -> str:
    lines = ["| f (Hz) | amplitude (um) | residual RMS (um) | ratio RMS | ratio at f | max residual (um) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if not r.get("ok"):
            lines.append(f"| {r['f_hz']:g} | {r['amp_um']:g} | failed: {r.get('error') or r.get('final_reason')} | | | |")
            continue
        lines.append(f"| {r['f_hz']:g} | {r['amp_um']:g} | {r['residual_rms_um']:.2f} | {r['ratio_rms']:.3f} | "
                     f"{r['ratio_f']:.3f} | {r['residual_max_um']:.1f} |")
    return "\n".join(lines)


def write(rows: list[dict], out_dir: Path, meta: dict) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = ["f_hz", "amp_um", "ok", "ratio_rms", "ratio_f", "residual_rms_um", "residual_max_um", "disturbance_rms_um",
            "final_state", "final_reason", "window_s", "wall_s", "error"]
    with open(out_dir / "sweep.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    (out_dir / "sweep.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    files = {"csv": str(out_dir / "sweep.csv"), "json": str(out_dir / "sweep.json")}
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return files
    fig, ax = plt.subplots(figsize=(7, 4))
    for a in sorted({r["amp_um"] for r in rows}):
        pts = sorted((r["f_hz"], r["ratio_rms"]) for r in rows if r["amp_um"] == a and r.get("ok"))
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"{a:g} um")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.plot([0.04, 0.5], [0.2, 0.2], color="r", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("eye motion frequency (Hz)")
    ax.set_ylabel("residual / disturbance (RMS)")
    ax.set_title("motion compensation, closed loop (lockstep)")
    ax.legend(title="amplitude")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "sweep.png", dpi=120)
    plt.close(fig)
    files["png"] = str(out_dir / "sweep.png")
    return files


class _SweepHooks:
    """The sweep's part of the lockstep loop (``retinject.harness.LoopHooks``): PAUSE right after START (hold the
    insertion, keep compensating), then after ``settle`` record the needle's axial motion beside the insertion
    against the eye's for ``window`` seconds; a stop out of PAUSED ends the point (reported as failed)."""

    def __init__(self, motion, tip0_xyz_m, warmup_s: float, f_hz: float, angle_deg: float) -> None:
        self.motion = motion
        self.tip0 = np.asarray(tip0_xyz_m, np.float64)
        self.settle = max(float(warmup_s), 1.5 / f_hz + 2.0)
        self.window = max(8.0, 2.0 / f_hz)
        self.tan_a = math.tan(math.radians(angle_deg))
        self.t_pause = math.nan
        self.t_end = math.inf
        self.res_t, self.res_r, self.res_m = [], [], []
        self.paused = False
        self.op = 0
        self.done = False

    def begin(self, trial) -> None:
        self.trial = trial

    def before_cycle(self, t_ns: int) -> None:
        pass

    def overruns(self, t_ns: int) -> int:
        return 0

    def command(self, t_ns: int) -> int:
        op, self.op = self.op, 0
        return op

    def after_cycle(self, t_ns: int, gt) -> None:
        from retinject.vocab.states import Command, State

        st = self.trial.state
        t = t_ns * 1e-9
        if st == int(State.APPROACH) and not self.paused:
            self.op = int(Command.PAUSE)  # next cycle: hold the insertion, keep compensating
        if st == int(State.PAUSED) and not self.paused:
            self.paused = True
            self.t_pause = t
            self.t_end = max(self.t_pause + 1.0, self.settle) + self.window
        if self.paused and st != int(State.PAUSED):
            self.done = True  # a stop (e.g. MOTION_UNCERTAIN): the point is reported as failed
            return
        if self.paused and t >= max(self.t_pause + 1.0, self.settle):
            tip = self.trial.robot.tip_xyz()  # (where the needle was this cycle: the set-points move it in step())
            z_mc = (tip[2] - self.tip0[2]) - (tip[0] - self.tip0[0]) * self.tan_a
            m = self.motion.z(t)
            self.res_t.append(t)
            self.res_r.append(z_mc - m)
            self.res_m.append(m)
        if t >= self.t_end:
            self.done = True

    def periods(self, t_ns: int) -> int:
        return 1

    def finished(self, t_ns: int, state: int) -> bool:
        return self.done  # (never the terminal-state rule: a point runs until its window or a stop)

    def end(self, t_ns: int) -> None:
        pass
