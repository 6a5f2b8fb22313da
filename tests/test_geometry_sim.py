"""Geometry against the simulator's exact ground truth (drivers/sim): full-resolution labels, and 4x-pooled
labels (the segmenter's output) with the full-resolution intensities."""
import math

import numpy as np
import pytest

from retinject.config import load_config
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import pool_labels

sim_world = pytest.importorskip("retinject.drivers.sim.world")


def _frames(seed, n=24, keep=(3, 9, 13, 17, 20, 23)):
    cfg = load_config().with_overrides({"sim.randomize_eye": True})
    w = sim_world.SimWorld(cfg, seed=seed)
    a = math.radians(cfg.robot.insertion_angle_deg)
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    tip0 = w.tip0_xyz_m
    zi, zr = (float(v) for v in w.tissue.layer_z(tip0[0], tip0[1]))
    travel = (zi - tip0[2] + 0.8 * (zr - zi)) / math.sin(a) + 60e-6
    v = travel / (n * w.frame_period_ns * 1e-9)
    out = []
    for i in range(n):
        f = w.acquire(i * w.frame_period_ns, lambda tn: tip0 + u * v * tn * 1e-9)
        if i in keep:
            ilm, rpe = w.last_layer_rows
            out.append((f.labels.copy(), f.image.copy(), f.truth, f.tips_xyz_m.copy(), ilm.copy(), rpe.copy()))
    return cfg, w.geom, out


@pytest.fixture(scope="module")
def sim():
    return _frames(7)


def _errors(geo, geom, frames, coarse):
    ax = geom.spacing.axial_m * 1e6
    lat = geom.spacing.lateral_m * 1e6
    rec = empty_estimate()
    errs, phases = [], []
    for lab, img, gt, tips, ilm_rows, rpe_rows in frames:
        if coarse:
            geo.run(pool_labels(lab, 4, 4), rec, intensities=img, row_scale=4, col_scale=4)
        else:
            geo.run(lab, rec)
        f = int(rec["flags"])
        assert f & F_NEEDLE_FOUND and f & F_LAYERS_FOUND, gt.phase
        s = int(rec["tip_slice"])
        assert abs(s - gt.tip_slice) <= 1
        tip_s = tips[s]  # the needle while the chosen slice was acquired
        # the layers as that slice drew them, at the estimated tip A-scan (as the accuracy experiment compares):
        # not ``gt``'s, which are under the tip at mid-acquisition - off the slice's plane and, in a frame that
        # punctures or presses, a moving dent later (seed 7: a just-punctured frame's hook, 2.5 rows apart)
        cols = np.arange(ilm_rows.shape[1])
        ilm_t = np.interp(float(rec["tip_ascan"]), cols, ilm_rows[s])
        rpe_t = np.interp(float(rec["tip_ascan"]), cols, rpe_rows[s])
        rel_t = (tip_s[2] / geom.spacing.axial_m - ilm_t) / (rpe_t - ilm_t)
        errs.append([(rec["tip_row"] - tip_s[2] / geom.spacing.axial_m) * ax,
                     (rec["tip_ascan"] - tip_s[0] / geom.spacing.lateral_m) * lat,
                     (rec["ilm_row"] - ilm_t) * ax, (rec["rpe_row"] - rpe_t) * ax,
                     (rec["rel_depth"] - rel_t) * 100])
        phases.append(gt.phase)
    return np.abs(np.array(errs)), phases


def test_full_resolution_labels_within_a_few_um(sim):
    cfg, geom, frames = sim
    e, phases = _errors(Geometry(geom, cfg), geom, frames, coarse=False)
    assert {"outside", "inside"} <= set(phases)
    assert e[:, 0].max() < 8.0 and e[:, 1].max() < 10.0, e  # tip depth / lateral (um)
    assert e[:, 2].max() < 6.0 and e[:, 3].max() < 6.0, e  # ILM / RPE at the tip A-scan (um)
    assert e[:, 4].max() < 3.0, e  # relative depth (% of thickness)


def test_coarse_labels_with_intensities_within_a_few_um(sim):
    cfg, geom, frames = sim
    e, _ = _errors(Geometry(geom, cfg), geom, frames, coarse=True)
    # 4x labels: one label pixel is 13 um deep and 16 um wide; the tip is refined at full resolution
    assert np.median(e[:, 0]) < 6.0 and e[:, 0].max() < 20.0, e
    assert np.median(e[:, 1]) < 6.0 and e[:, 1].max() < 20.0, e
    assert np.median(e[:, 2]) < 6.0 and np.median(e[:, 3]) < 6.0, e
    assert e[:, 4].max() < 8.0, e
