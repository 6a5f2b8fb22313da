"""Calibration figures of the simulator next to the real-data facts of DESIGN.md sec. 6.

    .venv/bin/python benchmarks/sim_stats.py [--eyes 12] [--frames 20] [--json]

Simulates ``--eyes`` random eyes (``sim.randomize_eye``, ``sim.randomize_appearance``), each a constant-speed
insertion to relative depth 0.65 over ``--frames`` B5-scans, and measures on the rendered labels what the
design card measured on 44 annotated real B5-scans.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

REAL = {
    "thickness_rows_median": 148, "thickness_rows_iqr": [140, 159], "thickness_rows_p10_p90": [133, 172],
    "near_tip_thickness_median": 143, "near_tip_thickness_p10": 106, "ilm_row_median": 172,
    "needle_absent_slice_fraction": 0.20, "ilm_visible_under_shaft": 0.25, "rpe_visible_under_shaft": 0.20,
}


def first(m):
    return np.where(m.any(axis=0), m.argmax(axis=0), -1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--eyes", type=int, default=12)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from retinject.drivers.sim.oct_render import NO_NEEDLE
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config

    cfg = load_config(overrides=["sim.randomize_eye=true", "sim.randomize_appearance=true"])
    absent, ilm_vis, rpe_vis, th_all, th_near, ilm_rows = [], [], [], [], [], []
    for seed in range(a.eyes):
        w = SimWorld(cfg, seed=seed)
        t = w.tissue
        u = np.array([math.cos(t.angle_rad), 0.0, math.sin(t.angle_rad)])
        tip0 = w.tip0_xyz_m
        speed = t.travel_to_rel_depth(0.65) / (a.frames * w.frame_period_ns * 1e-9)
        for k in range(a.frames):
            fr = w.acquire(k * w.frame_period_ns, lambda tn: tip0 + u * speed * tn * 1e-9)
            lab = fr.labels
            ntop = w.renderer.needle_rows(fr.tips_xyz_m)
            for s in range(lab.shape[0]):
                absent.append(not (lab[s] == 1).any())
                fi, fr_ = first(lab[s] == 2), first(lab[s] == 3)
                both = (fi >= 0) & (fr_ >= 0)
                th_all.extend((fr_ - fi)[both][::10])
                ilm_rows.extend(fi[fi >= 0][::10])
                cols = np.nonzero((ntop[s] != NO_NEEDLE) & (ntop[s] >= 0))[0]
                if len(cols):
                    ilm_vis.append((fi[cols] >= 0).mean())
                    rpe_vis.append((fr_[cols] >= 0).mean())
            g = fr.truth
            s, c = g.tip_slice, int(round(g.tip_ascan))
            fi, fr_ = first(lab[s] == 2), first(lab[s] == 3)
            sl = slice(max(0, c - 40), c + 41)
            both = (fi[sl] >= 0) & (fr_[sl] >= 0)
            th_near.extend((fr_[sl] - fi[sl])[both])
    sim = {
        "thickness_rows_median": float(np.median(th_all)),
        "thickness_rows_iqr": [float(v) for v in np.percentile(th_all, [25, 75])],
        "thickness_rows_p10_p90": [float(v) for v in np.percentile(th_all, [10, 90])],
        "near_tip_thickness_median": float(np.median(th_near)),
        "near_tip_thickness_p10": float(np.percentile(th_near, 10)),
        "ilm_row_median": float(np.median(ilm_rows)),
        "needle_absent_slice_fraction": float(np.mean(absent)),
        "ilm_visible_under_shaft": float(np.mean(ilm_vis)),
        "rpe_visible_under_shaft": float(np.mean(rpe_vis)),
    }
    for k, v in sim.items():
        print(f"{k:30s} sim {v!s:28s} real {REAL[k]}")
    if a.json:
        print(json.dumps({"sim": sim, "real": REAL, "eyes": a.eyes, "frames": a.frames}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
