"""Geometry chain: cost on one core against the plain NumPy/OpenCV reference, allocations, and accuracy
against the simulator's ground truth by phase.

    .venv/bin/python benchmarks/bench_geometry.py [--runs 500] [--eyes 3] [--frames 40] [--cpu 0] [--json]

Timing: whole chain (``Geometry.run``) on (5, 1024, 1000) simulated label volumes (needle outside, at the
border and inside), after warm-up, pinned to one CPU; wall-clock and thread-CPU per run, median / p99 / max.
Also 4x-coarser labels (5, 256, 250) with full-resolution uint8 intensities (the segmenter's output). The
reference is ``retinject.rt.geometry.reference.chain_ref`` run in the same process: the same steps in plain NumPy
with the layers filled the paper's way (OpenCV Navier-Stokes, if ``opencv-python-headless`` is installed;
a benchmark-only dependency) and, separately, with the NumPy version of our spline fill.

Accuracy: ``--eyes`` randomised eyes (anatomy and appearance), each an insertion along the needle axis from
above the ILM to ~0.85 relative depth in ``--frames`` B5-scans. Per phase (outside / border / inside):
|error| mean and p95 in um of the tip depth (row), tip lateral position, ILM and RPE depth at the tip A-scan,
and the relative depth (in % of thickness), for (a) full-resolution labels, (b) 4x labels + full-res
intensities, (c) 4x labels alone. Truth: the world's state at mid-acquisition; the tip is also compared with
the needle's position while its own slice was acquired ("tip@slice"), which removes the needle's motion
during the 115 ms acquisition. Inpainting: |error| of the filled ILM/RPE under the needle's shadow (all
unobserved A-scans), ours vs OpenCV Navier-Stokes on the same observations. Timings on a shared 2-core
machine include time stolen by other processes (the CPU-time column is the chain's own cost).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def _stats(ts_ns):
    a = np.asarray(ts_ns, dtype=np.float64) / 1e6
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "n": int(len(a))}


def _insertion(cfg, seed, n_frames):
    """Yield (frame, world) along one insertion from tip0 to ~0.85 relative depth."""
    from retinject.drivers.sim.world import SimWorld

    c = cfg.with_overrides({"sim.randomize_eye": True, "sim.randomize_appearance": True})
    w = SimWorld(c, seed=seed)
    a = math.radians(cfg.robot.insertion_angle_deg)
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    tip0 = w.tip0_xyz_m
    z_ilm, z_rpe = w.tissue.layer_z(tip0[0], tip0[1])
    # travel along u until the undeformed tip would sit at 0.85 of the thickness (plus the dent before puncture)
    travel = (float(z_ilm) - tip0[2] + 0.85 * (float(z_rpe) - float(z_ilm))) / math.sin(a) + 60e-6
    period = w.frame_period_ns
    v = travel / (n_frames * period * 1e-9)
    for i in range(n_frames):
        t0 = i * period
        f = w.acquire(t0, lambda tn: tip0 + u * v * tn * 1e-9)
        yield f, w, v


def _truth_maps(w):
    ilm = getattr(w, "_ilm", None)
    rpe = getattr(w, "_rpe", None)
    if ilm is None or rpe is None:
        ilm = np.empty((w.geom.n_slices, w.geom.n_ascans))
        rpe = np.empty_like(ilm)
        w.tissue.layer_rows(ilm, rpe)
    return ilm, rpe


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=500, help="timed runs of the chain per input kind")
    ap.add_argument("--ref-runs", type=int, default=15, help="timed runs of each reference")
    ap.add_argument("--eyes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40, help="B5-scans per insertion")
    ap.add_argument("--cpu", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {a.cpu})
        except OSError as e:
            print(f"warning: cannot pin to CPU {a.cpu}: {e}", file=sys.stderr)

    from retinject.config import load_config
    from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate
    from retinject.rt.geometry import reference as R
    from retinject.rt.geometry.pipeline import Geometry
    from retinject.tools.train.data import coarse_labels

    try:
        import cv2  # noqa: F401

        have_cv2 = True
    except ImportError:
        have_cv2 = False
    cfg = load_config()
    geom = cfg.scan_geometry()
    ax_um, lat_um = geom.spacing.axial_m * 1e6, geom.spacing.lateral_m * 1e6
    geo = Geometry(geom, cfg)
    t = time.perf_counter()
    geo.warmup()
    warm_s = time.perf_counter() - t
    ns, nr, na = geom.shape
    co_shape = (ns, nr // 4, na // 4)

    # ------------------------------------------------------------------ frames for timing: one insertion
    frames = []
    for f, w, _ in _insertion(cfg, 1000, 12):
        co = np.zeros(co_shape, np.uint8)
        coarse_labels(f.labels, 4, 4, co)
        frames.append((f.labels.copy(), f.image.copy(), co, f.truth.phase))
    rec = empty_estimate()
    timing = {}
    for kind in ("full_labels", "coarse4_labels+intensities"):
        wall, cpu = [], []
        for i in range(a.runs):
            lab, img, co, _ = frames[i % len(frames)]
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            if kind == "full_labels":
                geo.run(lab, rec)
            else:
                geo.run(co, rec, intensities=img, row_scale=4, col_scale=4)
            cpu.append(time.thread_time_ns() - c0)
            wall.append(time.perf_counter_ns() - t0)
        timing[kind] = {"wall": _stats(wall), "cpu": _stats(cpu)}
    refs = {}
    for name, kw in (("numpy+opencv_ns", {"inpaint": "ns"}), ("numpy_spline", {"inpaint": "spline"})):
        if name.startswith("numpy+opencv") and not have_cv2:
            continue
        ts = []
        for i in range(a.ref_runs):
            lab = frames[i % len(frames)][0]
            t0 = time.perf_counter_ns()
            R.chain_ref(lab, geom, cfg.geometry, **kw)
            ts.append(time.perf_counter_ns() - t0)
        refs[name] = _stats(ts)
    for name, st in refs.items():
        st["ratio_vs_numba_full_labels"] = st["median_ms"] / timing["full_labels"]["wall"]["median_ms"]

    # ------------------------------------------------------------------ allocations (NRT counters if enabled)
    alloc = {"note": "run tests/test_geometry_alloc.py for the NRT + tracemalloc proof"}
    try:
        from numba.core.runtime import rtsys

        s0 = rtsys.get_allocation_stats()
        for i in range(100):
            geo.run(frames[i % len(frames)][0], rec)
        s1 = rtsys.get_allocation_stats()
        alloc = {"nrt_allocs_per_run": (s1.alloc - s0.alloc) / 100.0, "array_args": Geometry.N_ARRAY_ARGS}
    except Exception as e:  # stats disabled (NUMBA_NRT_STATS unset)
        alloc["nrt"] = f"unavailable ({type(e).__name__}); set NUMBA_NRT_STATS=1"

    # ------------------------------------------------------------------ accuracy on simulated insertions
    modes = ("full_labels", "coarse4+intensities", "coarse4_labels_only")
    errs = {m: {} for m in modes}
    inp = {m: {"ours": [], "ns": []} for m in modes}
    found = {m: [0, 0] for m in modes}
    for eye in range(a.eyes):
        for f, w, v in _insertion(cfg, 2000 + eye, a.frames):
            gt = f.truth
            ilm_map, rpe_map = _truth_maps(w)
            co = np.zeros(co_shape, np.uint8)
            coarse_labels(f.labels, 4, 4, co)
            for m in modes:
                if m == "full_labels":
                    geo.run(f.labels, rec)
                    cs = 1
                elif m == "coarse4+intensities":
                    geo.run(co, rec, intensities=f.image, row_scale=4, col_scale=4)
                    cs = 4
                else:
                    geo.run(co, rec, row_scale=4, col_scale=4)
                    cs = 4
                needle_visible = bool((f.labels == 1).any())
                if not needle_visible:
                    continue
                found[m][1] += 1
                fl = int(rec["flags"])
                if not (fl & F_NEEDLE_FOUND and fl & F_LAYERS_FOUND):
                    continue
                found[m][0] += 1
                s = int(rec["tip_slice"])
                tip_s = f.tips_xyz_m[s]
                e = errs[m].setdefault(gt.phase, {k: [] for k in
                                                  ("tip_depth", "tip_depth@slice", "tip_lateral@slice", "ilm", "rpe",
                                                   "rel_depth_pct")})
                e["tip_depth"].append(abs(float(rec["tip_row"]) - gt.tip_row) * ax_um)
                e["tip_depth@slice"].append(abs(float(rec["tip_row"]) - tip_s[2] / geom.spacing.axial_m) * ax_um)
                e["tip_lateral@slice"].append(abs(float(rec["tip_ascan"]) - tip_s[0] / geom.spacing.lateral_m) * lat_um)
                e["ilm"].append(abs(float(rec["ilm_row"]) - gt.ilm_row) * ax_um)
                e["rpe"].append(abs(float(rec["rpe_row"]) - gt.rpe_row) * ax_um)
                e["rel_depth_pct"].append(abs(float(rec["rel_depth"]) - gt.rel_depth) * 100)
                # inpainting under the shadow: every unobserved label column of the frame
                if m != "coarse4_labels_only":
                    nc = (na // cs)
                    cols = np.clip(np.round((np.arange(nc) + 0.5) * cs - 0.5).astype(int), 0, na - 1)
                    for k, truth in ((0, ilm_map), (1, rpe_map)):
                        obs = geo.rows[1 + k, :, :nc]
                        gap = ~np.isfinite(obs)
                        if not gap.any():
                            continue
                        tr = truth[:, cols]
                        inp[m]["ours"].extend((np.abs(geo.filled[k, :, :nc] - tr)[gap] * ax_um).tolist())
                        if have_cv2:
                            inp[m]["ns"].extend((np.abs(R.ns_inpaint_ref(obs.copy()) - tr)[gap] * ax_um).tolist())

    def summ(vals):
        v = np.asarray(vals)
        return {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "n": int(len(v))} if len(v) else None

    acc = {m: {ph: {k: summ(v) for k, v in d.items()} for ph, d in errs[m].items()} for m in modes}
    inpaint = {m: {k: summ(v) for k, v in d.items()} for m, d in inp.items() if d["ours"]}
    result = {
        "warmup_s": warm_s,
        "timing": timing,
        "reference": refs,
        "targets": {"median_ms": 1.0, "p99_ms": 2.0},
        "allocations": alloc,
        "accuracy_um": acc,
        "found": {m: {"found": v[0], "needle_visible": v[1]} for m, v in found.items()},
        "inpainting_under_shadow_um": inpaint,
        "eyes": a.eyes,
        "frames_per_eye": a.frames,
        "opencv": have_cv2,
    }
    # ------------------------------------------------------------------ human table
    print(f"geometry chain, one core (warm-up {warm_s:.1f} s); timings noisy on a shared machine")
    for k, d in timing.items():
        print(f"  {k:30s} wall median {d['wall']['median_ms']:.3f} ms  p99 {d['wall']['p99_ms']:.3f}  "
              f"max {d['wall']['max_ms']:.2f} | cpu median {d['cpu']['median_ms']:.3f} p99 {d['cpu']['p99_ms']:.3f}")
    for name, st in refs.items():
        print(f"  reference {name:20s} median {st['median_ms']:.1f} ms  -> x{st['ratio_vs_numba_full_labels']:.0f} slower")
    print(f"  allocations: {alloc}")
    print("accuracy |error| mean / p95 (um; rel. depth in % of thickness); found = frames with a visible needle")
    for m in modes:
        print(f"  [{m}] found {found[m][0]}/{found[m][1]}")
        for ph in ("outside", "border", "inside"):
            if ph not in acc[m]:
                continue
            row = "  ".join(f"{k} {d['mean']:.1f}/{d['p95']:.1f}" for k, d in acc[m][ph].items() if d)
            print(f"    {ph:8s} n={acc[m][ph]['tip_depth']['n']:3d}  {row}")
    for m, d in inpaint.items():
        ns_txt = f"  OpenCV NS {d['ns']['mean']:.1f}/{d['ns']['p95']:.1f}" if d.get("ns") else ""
        print(f"  inpainted layers under the shadow [{m}]: ours {d['ours']['mean']:.1f}/{d['ours']['p95']:.1f} um"
              f" (n={d['ours']['n']}){ns_txt}")
    if a.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
