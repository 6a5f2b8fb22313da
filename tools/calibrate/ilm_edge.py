"""Calibrate ``geometry.ilm_edge_offset_rows``: how far below the ILM the refinement's edge lies.

The ILM refinement (``retinject.rt.geometry.surfaces.refine_rows``) puts a surface at the strongest dark-to-bright step
of the full-resolution A-scans of a label column. At the ILM that step lags the surface: the first rows of the
nerve-fibre layer are blurred by the axial PSF and often speckle-dark. This tool measures the lag the way the
pipeline meets it: randomised eyes and OCT appearances (no needle, a seed apart from the segmenter's training
and validation seeds), the renderer's labels pooled to the network's 4 x 4 label pixels, the refinement
searching around each label pixel with the parameters of ``retinject.rt.geometry.pipeline.Geometry`` (window,
smoothing, contrast, A-scans per column), and the result compared with the exact ILM row the renderer drew (mean over the
label column's A-scans). It prints the lag's median (the value to configure), mean and spread, in rows and um.

    python -m retinject.tools.calibrate.ilm_edge [--frames 400] [--seed 777] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

CAL_SEED = 777  # apart from training (0, 1) and validation (90001) seeds


def measure(frames: int = 400, seed: int = CAL_SEED, cfg=None, pool: int = 4) -> dict:
    """Edge lag statistics (rows) over every label column with an ILM label, ``frames`` B5-scans."""
    from retinject.drivers.sim.oct_render import OctRenderer
    from retinject.drivers.sim.tissue import EyeParams, Tissue
    from retinject.config import load_config
    from retinject.rt.geometry.pipeline import FP_REF_CONTRAST, FP_REF_HW, IP_MAX_ASCANS, IP_SMOOTH, Geometry
    from retinject.rt.geometry.surfaces import coarse_rows, first_occurrence, refine_rows
    from retinject.tools.train.data import coarse_labels

    if frames < 1:
        raise ValueError(f"--frames {frames}: need at least one frame")
    cfg = cfg or load_config()
    geom = cfg.scan_geometry()
    geo = Geometry(geom, cfg)  # the refinement's parameters, as the pipeline uses them (uint8 intensities)
    hw, contrast = geo.fp[FP_REF_HW], geo.fp[FP_REF_CONTRAST]
    smooth, n_asc = int(geo.ip[IP_SMOOTH]), int(geo.ip[IP_MAX_ASCANS])
    ns, nr, na = geom.shape
    rng = np.random.default_rng([seed, 0xED6E])
    ren = OctRenderer(geom, seed=seed, randomize=True)
    img = np.empty(geom.shape, np.uint8)
    lab = np.empty(geom.shape, np.uint8)
    ilm = np.empty((ns, na))
    rpe = np.empty((ns, na))
    hv, wv = nr // pool, na // pool
    coarse = np.zeros((ns, hv, wv), np.uint8)
    first = np.zeros((4, ns, wv), np.int32)
    blk = np.zeros(512, np.int64)
    raw = np.zeros((ns, wv))
    ref = np.zeros((ns, wv))
    work = np.zeros(nr)
    lags = []
    for _ in range(frames):
        tissue = Tissue(EyeParams.sample(rng), geom)
        tip = np.array([-3e-3, 0.0, 0.0])  # left of the scan: no needle in the image
        tissue.advance(0.0, tip)
        ren.render(tissue, tip, img, lab, frame_seed=int(rng.integers(2**62)))
        tissue.layer_rows(ilm, rpe)
        coarse_labels(lab, pool, pool, coarse)
        first_occurrence(coarse, first, blk)
        coarse_rows(first[2], float(pool), raw)
        refine_rows(img, raw, float(pool), float(pool), hw, smooth, contrast, n_asc, 0.0, ref, work)
        true_c = ilm[:, : wv * pool].reshape(ns, wv, pool).mean(axis=2)
        # refined points only: an unrefined one keeps its label value (so does a refined one that lands exactly on
        # its label centre, ~0.03 % of them, also left out)
        ok = np.isfinite(raw) & (ref != raw)
        lags.append((ref - true_c)[ok])
    v = np.concatenate(lags)
    ax_um = geom.spacing.axial_m * 1e6
    return {"frames": frames, "seed": seed, "points": int(v.size), "median_rows": float(np.median(v)),
            "mean_rows": float(v.mean()), "std_rows": float(v.std()), "p05_rows": float(np.percentile(v, 5)),
            "p95_rows": float(np.percentile(v, 95)), "axial_um": ax_um,
            "configured_rows": float(cfg.geometry.ilm_edge_offset_rows)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Put the printed median into [geometry] ilm_edge_offset_rows.")
    p.add_argument("--frames", type=int, default=400, help="simulated B5-scans (default 400, ~12 s)")
    p.add_argument("--seed", type=int, default=CAL_SEED, help=f"eye/appearance seed (default {CAL_SEED})")
    p.add_argument("--json", action="store_true", help="one JSON object as the last line")
    a = p.parse_args(argv)
    try:
        r = measure(a.frames, a.seed)
    except ValueError as e:
        print(f"ilm_edge: {e}", file=sys.stderr)
        return 2
    ax = r["axial_um"]
    print(f"ILM edge lag over {r['points']} refined label columns of {r['frames']} B5-scans (seed {r['seed']}): "
          f"median {r['median_rows']:.2f} rows ({r['median_rows'] * ax:.1f} um), mean {r['mean_rows']:.2f}, "
          f"std {r['std_rows']:.2f}, p5..p95 {r['p05_rows']:.2f}..{r['p95_rows']:.2f} rows; "
          f"configured geometry.ilm_edge_offset_rows = {r['configured_rows']:.2f}")
    if a.json:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
