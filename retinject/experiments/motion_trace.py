"""Motion diagnosis per eye: what the motion estimator took in, what it predicted, and the truth.

``retinject experiment motion --trace SEEDS`` runs each eye's Table II trial in lockstep (the ``experiment
targeting`` trial: ``--ablation``, virtual layer, ``--p``, ``--vmax``) and records every frame's per-slice
offsets exactly as ``MotionEstimator.ingest`` took them, with the eye's true axial motion at each slice's
acquisition time (``Tissue.eye_motion`` of the same eye). Per eye it reports, in um:

* the **measurement error** (offset minus truth, less each slice's median: the reference frame's own offset is
  arbitrary): SD over slices, the SD of the frame means (the frame-common part, which the slices of one frame
  share) and the lag-1 correlation of the frame means (white: ~0), and the share of *wrong* frames (the frame
  mean more than 3 SD of the frame means from the truth);
* the **estimator's error** one frame ahead: after frame k, the published model at frame k+1's slice times
  (the filter's own model, gains 1) and the controller's prediction (the model with its never-amplify gains)
  against the truth, RMS and p95, over the frames after START (``STATE >= APPROACH``); with ``--replay`` the
  same from a fresh estimator run offline on the recorded input, so that a change to the filter can be judged on
  the eyes' recordings in about a second each, without rerunning the trials;
* the trial's outcome: success, final error, the reason it ended, the hold and injection tracking residuals.

The recordings (``trace-<seed>.npz``: ``t_acq_ns`` (F,), ``off_m`` (F, ns), ``truth_m`` (F, ns), ``live``
(F, k) of the published ``mo_*`` fields, ``started`` (F,) bool) go to ``--out``. SI units inside; um printed.
"""
from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import numpy as np

LIVE_FIELDS = ("mo_t_ref_ns", "mo_z_m", "mo_v_m_s", "mo_a1_m", "mo_b1_m", "mo_w1_rad_s", "mo_g1", "mo_a2_m", "mo_b2_m",
               "mo_w2_rad_s", "mo_g2", "mo_flags")


@contextlib.contextmanager
def recording_ingest(sink: list):
    """Within the block every ``MotionEstimator.ingest`` of this process appends ``(estimator, t_acq_ns,
    offsets copy, published fields or None)`` to ``sink`` (the estimator itself is unchanged)."""
    from retinject.rt.motion import MotionEstimator

    orig = MotionEstimator.ingest

    def ingest(self, off_m, t_acq_ns, out=None):
        off = np.array(off_m, np.float64)
        orig(self, off_m, t_acq_ns, out)
        live = None if out is None else np.array([float(out[k]) for k in LIVE_FIELDS])
        sink.append((self, int(t_acq_ns), off, live))

    MotionEstimator.ingest = ingest
    try:
        yield sink
    finally:
        MotionEstimator.ingest = orig


def slice_times_ns(t_acq_ns: np.ndarray, ns: int, acq_s: float) -> np.ndarray:
    """(F, ns) acquisition time of each slice: ``t_acq + (s - (ns - 1) / 2) * acq / ns`` (as the estimator)."""
    s = np.arange(ns) - 0.5 * (ns - 1)
    return t_acq_ns[:, None] + np.round(s[None, :] * acq_s / ns * 1e9).astype(np.int64)


def _model(live_row: np.ndarray, t_ns: np.ndarray, gains: bool) -> np.ndarray:
    from retinject.rt.motion import predict

    t_ref, d, v, a1, b1, w1, g1, a2, b2, w2, g2, _ = live_row
    if not math.isfinite(d):
        return np.full(t_ns.shape, np.nan)
    g1 = g1 if gains and math.isfinite(g1) else 1.0
    g2 = g2 if gains and math.isfinite(g2) else 1.0
    z = lambda x: x if math.isfinite(x) else 0.0  # an unlocked oscillator is out of the model
    return np.array([predict(d, v, z(a1), z(b1), z(w1), g1, z(a2), z(b2), z(w2), g2, (int(t) - int(t_ref)) * 1e-9)
                     for t in t_ns.ravel()]).reshape(t_ns.shape)


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"rms_um": None, "p95_um": None, "n": 0}
    return {"rms_um": round(float(np.sqrt(np.mean(x * x))) * 1e6, 2),
            "p95_um": round(float(np.percentile(np.abs(x), 95)) * 1e6, 2), "n": int(x.size)}


def analyse(rec: dict, live: np.ndarray | None = None) -> dict:
    """Measurement and one-frame-ahead errors of one recording (``live``: published fields per frame to judge,
    default the recording's own)."""
    off, truth = rec["off_m"], rec["truth_m"]
    live = rec["live"] if live is None else live
    started = rec["started"]
    err = off - truth
    c = np.nanmedian(err, axis=0)  # per slice: its reference's own offset
    e = err - c[None, :]
    fm = np.nanmean(e, axis=1) if e.size else np.zeros(0)  # each frame's common error
    ok = np.isfinite(fm)
    fsd = float(np.std(fm[ok])) if ok.sum() > 2 else math.nan
    lag1 = float(np.corrcoef(fm[ok][:-1], fm[ok][1:])[0, 1]) if ok.sum() > 3 else math.nan
    within = e - fm[:, None]
    wrong = int(np.sum(np.abs(fm[ok]) > 3.0 * fsd)) if math.isfinite(fsd) else 0
    out = {"frames": int(len(off)), "meas_sd_um": round(float(np.nanstd(e)) * 1e6, 2),
           "frame_common_sd_um": round(fsd * 1e6, 2), "within_frame_sd_um": round(float(np.nanstd(within)) * 1e6, 2),
           "frame_lag1": round(lag1, 3), "wrong_frames": wrong}
    # one frame ahead: the model after frame k at frame k+1's slice times, against truth (+ the common offset)
    t_sl = rec["t_slices_ns"]
    own, ctl = [], []
    cm = float(np.nanmean(c)) if np.isfinite(c).any() else 0.0
    for k in range(len(off) - 1):
        if not started[k + 1]:
            continue
        tr = truth[k + 1] + cm
        own.append(_model(live[k], t_sl[k + 1], False) - tr)
        ctl.append(_model(live[k], t_sl[k + 1], True) - tr)
    own_a = np.concatenate(own) if own else np.zeros(0)
    ctl_a = np.concatenate(ctl) if ctl else np.zeros(0)
    # a constant offset of the model (its drift started from the first frame) does not matter for compensation
    for a in (own_a, ctl_a):
        if np.isfinite(a).any():
            a -= np.nanmedian(a)
    out["model_1f"] = _stats(own_a)
    out["controller_1f"] = _stats(ctl_a)
    # locks lost after START (an oscillator leaving the model mid-insertion: a transient each time)
    from retinject.vocab.estimate import MO_LOCK1, MO_LOCK2, MO_READY

    fl = np.nan_to_num(live[:, LIVE_FIELDS.index("mo_flags")]).astype(np.int64)
    for name, bit in (("lock1_losses", MO_LOCK1), ("lock2_losses", MO_LOCK2)):
        on = (fl & bit) > 0
        out[name] = int(np.sum(on[:-1] & ~on[1:] & started[1:])) if len(on) > 1 else 0
    ready = np.nonzero((fl & MO_READY) > 0)[0]  # when the model first let START go (s from the first frame)
    out["t_ready_s"] = round(float(rec["t_acq_ns"][ready[0]] - rec["t_acq_ns"][0]) * 1e-9, 2) if ready.size else None
    return out


def replay(rec: dict, overrides: dict | None = None) -> np.ndarray:
    """A fresh ``MotionEstimator`` over the recorded offsets, configured as the trial was plus ``overrides``
    (e.g. ``{"motion.meas_noise_um": 4}``): the published fields per frame, (F, len(LIVE_FIELDS))."""
    from retinject.config import load_config
    from retinject.rt.motion import MotionEstimator
    from retinject.vocab.estimate import empty_estimate

    cfg = load_config().with_overrides({**json.loads(str(rec.get("overrides_json", "{}"))), **dict(overrides or {})})
    m = MotionEstimator(cfg, cfg.scan_geometry())
    out = empty_estimate()
    live = np.zeros((len(rec["off_m"]), len(LIVE_FIELDS)))
    for k, (t, off) in enumerate(zip(rec["t_acq_ns"], rec["off_m"])):
        m.ingest(np.array(off), int(t), out)
        live[k] = [float(out[f]) for f in LIVE_FIELDS]
    return live


def trace_eye(seed: int, ablation: str = "motion_random_mc", p: float = 0.6, vmax: float = 0.3,
              overrides: dict | None = None) -> tuple[dict, dict]:
    """Run one eye's trial with its motion input recorded: (recording, outcome)."""
    from retinject.drivers.sim.tissue import Tissue
    from retinject.drivers.sim.world import SimWorld
    from retinject.experiments.lockstep import run_trial, trial_config
    from retinject.experiments.targeting import plan

    spec = plan(1, ablations=(ablation,), methods=("virtual_layer",), ps=(p,), vmaxs=(vmax,), replay=[seed],
                overrides=dict(overrides or {}))[0]
    sink: list = []
    with recording_ingest(sink):
        res = run_trial(spec)
    cfg = trial_config(spec)
    world = SimWorld(cfg, seed=int(spec.seed))  # the same eye, for its true motion
    tissue = Tissue(world.params, world.geom, angle_deg=cfg.robot.insertion_angle_deg)
    tissue.motion = world.motion
    calls = [c for c in sink if c[3] is not None]  # (the warm-up's own calls publish nothing)
    if calls:
        last = calls[-1][0]
        calls = [c for c in calls if c[0] is last]
    ns = world.geom.n_slices
    acq_s = float(cfg.sim.frame_period)
    t_acq = np.array([c[1] for c in calls], np.int64)
    t_sl = slice_times_ns(t_acq, ns, acq_s) if len(t_acq) else np.zeros((0, ns), np.int64)
    truth = np.vectorize(lambda t: tissue.eye_motion(t * 1e-9))(t_sl) if t_sl.size else np.zeros((0, ns))
    t_start = next((t for t, s, _ in res.get("transitions", []) if s == "APPROACH"), math.inf)
    rec = {"t_acq_ns": t_acq, "t_slices_ns": t_sl, "off_m": np.array([c[2] for c in calls]).reshape(-1, ns),
           "truth_m": np.asarray(truth, float).reshape(-1, ns), "live": np.array([c[3] for c in calls]).reshape(
               -1, len(LIVE_FIELDS)), "started": t_acq * 1e-9 >= t_start,
           "overrides_json": np.array(json.dumps(spec.overrides, default=str))}  # the trial's configuration
    return rec, res


def _trace_job(job: tuple) -> tuple:
    seed, ablation, p, vmax, overrides = job
    rec, res = trace_eye(seed, ablation, p, vmax, overrides)
    return seed, rec, outcome(res)


def trace_eyes(seeds, ablation: str = "motion_random_mc", p: float = 0.6, vmax: float = 0.3,
               overrides: dict | None = None, workers: int = 1):
    """``trace_eye`` of each seed, in ``workers`` processes: yields (seed, recording, outcome) as they end."""
    jobs = [(int(s), ablation, float(p), float(vmax), dict(overrides or {})) for s in seeds]
    if workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            yield _trace_job(j)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as ex:
        for fut in as_completed([ex.submit(_trace_job, j) for j in jobs]):
            yield fut.result()


def outcome(res: dict) -> dict:
    """The trial's verdict in a few fields (um)."""
    return {"success": bool(res.get("success")), "final_error_um": res.get("final_error_um"),
            "final": [res.get("final_state"), res.get("final_reason")],
            "in_band_during_injection": res.get("in_band_during_injection"),
            "hold_rms_um": res.get("track_hold_rms_um"), "inject_rms_um": res.get("track_inject_rms_um")}


def save(rec: dict, path: Path) -> None:
    np.savez_compressed(path, **rec)


def load(path: Path) -> dict:
    """A recording written by ``save``; ValueError (one line) for anything else."""
    need = {"t_acq_ns", "t_slices_ns", "off_m", "truth_m", "live", "started"}
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(getattr(z, "files", ()))
            if not need <= files:
                raise ValueError("missing " + ", ".join(sorted(need - files)))
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: not a motion trace ({e})") from None
    except Exception as e:  # a damaged archive (zipfile's own errors)
        raise ValueError(f"{path}: not a motion trace ({type(e).__name__}: {e})") from None


def row_text(seed, a: dict, o: dict | None = None, r: dict | None = None) -> str:
    f = lambda x: "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:g}"
    s = (f"eye {seed}: meas SD {f(a['meas_sd_um'])} (frame-common {f(a['frame_common_sd_um'])}, lag-1 "
         f"{f(a['frame_lag1'])}, within {f(a['within_frame_sd_um'])}), wrong frames {a['wrong_frames']}/{a['frames']}; "
         f"1 frame ahead: model {f(a['model_1f']['rms_um'])} RMS / p95 {f(a['model_1f']['p95_um'])}, controller "
         f"{f(a['controller_1f']['rms_um'])} / {f(a['controller_1f']['p95_um'])}, locks lost {a['lock1_losses']}+"
         f"{a['lock2_losses']}")
    if r is not None:
        s += f"; replayed: model {f(r['model_1f']['rms_um'])} / {f(r['model_1f']['p95_um'])}, controller " \
             f"{f(r['controller_1f']['rms_um'])} / {f(r['controller_1f']['p95_um'])}, locks lost " \
             f"{r['lock1_losses']}+{r['lock2_losses']}"
    if o is not None:
        s += (f"; {'success' if o['success'] else 'FAILED'} {f(o['final_error_um'])} um, ended {o['final'][0]} "
              f"({o['final'][1]}), hold RMS {f(o['hold_rms_um'])}, injection RMS {f(o['inject_rms_um'])}")
    return s


def summary(rows: list[dict]) -> dict:
    """Over eyes: the mean and worst of the one-frame errors (um) and the locks lost, recorded and replayed."""
    out = {"eyes": len(rows)}
    for tag, key in (("recorded", None), ("replayed", "replayed")):
        rs = [r if key is None else r.get(key) for r in rows]
        rs = [r for r in rs if r]
        if not rs:
            continue
        for part in ("model_1f", "controller_1f"):
            v = np.array([r[part]["rms_um"] for r in rs if r[part]["rms_um"] is not None], float)
            out[f"{tag}_{part}_rms_mean_um"] = round(float(v.mean()), 2) if v.size else None
            out[f"{tag}_{part}_rms_worst_um"] = round(float(v.max()), 2) if v.size else None
        out[f"{tag}_locks_lost"] = [int(sum(r["lock1_losses"] for r in rs)), int(sum(r["lock2_losses"] for r in rs))]
        tr = [r.get("t_ready_s") for r in rs]
        out[f"{tag}_never_ready"] = sum(t is None for t in tr)
        out[f"{tag}_ready_worst_s"] = max((t for t in tr if t is not None), default=None)
    return out


def dumps(obj) -> str:
    return json.dumps(obj, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x))
