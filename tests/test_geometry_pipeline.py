"""Geometry.run: the record's fields and flags, bad input, resolution handling, synthetic ground truth."""
import numpy as np
import pytest

from retinject.config import load_config
from retinject.vocab.estimate import (
    ESTIMATE_DTYPE,
    F_BAD_INPUT,
    F_ILM_INPAINTED,
    F_LAYERS_FOUND,
    F_NEEDLE_FOUND,
    F_RPE_INPAINTED,
    F_TIP_ABOVE_ILM,
    empty_estimate,
)
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import pool_labels, synth_case
from retinject.vocab.scan import ScanGeometry

CFG = load_config()
GEOM = ScanGeometry()
AX, LAT = GEOM.spacing.axial_m, GEOM.spacing.lateral_m


@pytest.fixture(scope="module")
def geo():
    return Geometry(GEOM, CFG)


def _run(geo, lab, **kw):
    rec = empty_estimate()
    rec["frame_seq"] = 42
    rec["t_acq_ns"] = 7
    geo.run(lab, rec, **kw)
    assert rec["frame_seq"] == 42 and rec["t_acq_ns"] == 7  # times/sequence belong to the caller
    return rec


def test_record_fields_consistent(geo):
    c = synth_case(seed=11, depth_rows=50)
    rec = _run(geo, c.labels, target_p=0.4)
    f = int(rec["flags"])
    assert f & F_NEEDLE_FOUND and f & F_LAYERS_FOUND and not f & F_TIP_ABOVE_ILM
    assert rec["tip_slice"] == c.tip_slice
    assert abs(rec["tip_ascan"] - c.tip_ascan) < 1.5 and abs(rec["tip_row"] - c.tip_row) < 1.5
    i = int(round(c.tip_ascan))
    assert abs(rec["ilm_row"] - c.ilm[c.tip_slice, i]) < 1.5 and abs(rec["rpe_row"] - c.rpe[c.tip_slice, i]) < 3
    zt, zi, zr = rec["tip_z_m"], rec["ilm_z_m"], rec["rpe_z_m"]
    assert zt == pytest.approx(rec["tip_row"] * AX) and zi == pytest.approx(rec["ilm_row"] * AX)
    assert rec["thickness_m"] == pytest.approx(zr - zi)
    assert rec["rel_depth"] == pytest.approx((zt - zi) / (zr - zi))
    assert rec["target_p"] == 0.4 and rec["target_z_m"] == pytest.approx(zi + 0.4 * (zr - zi))
    assert rec["dist_m"] == pytest.approx(rec["target_z_m"] - zt)
    assert rec["ilm_median_z_m"] == pytest.approx(np.median(np.round(c.ilm)) * AX, rel=0.05)
    assert 0 < rec["confidence"] <= 1 and rec["n_inliers"] <= rec["n_needle_points"]
    # RPE under the tip is in the shadow -> filled, with its nearest observation some distance away
    assert f & F_RPE_INPAINTED and rec["rpe_conf_m"] > 0
    assert rec["ilm_conf_m"] >= 0


def test_tip_above_ilm_flag(geo):
    c = synth_case(seed=12, depth_rows=-40)
    rec = _run(geo, c.labels)
    assert int(rec["flags"]) & F_TIP_ABOVE_ILM and rec["rel_depth"] < 0 and rec["dist_m"] > 0
    assert int(rec["flags"]) & F_ILM_INPAINTED  # the needle shadows the ILM below the tip


@pytest.mark.parametrize("what", ["empty", "no_needle", "no_layers", "few_needle"])
def test_missing_classes_give_clear_flags_and_nan(geo, what):
    c = synth_case(seed=13, needle=what != "no_needle")
    lab = c.labels.copy()
    if what == "empty":
        lab[:] = 0
    elif what == "no_layers":
        lab[lab >= 2] = 0
    elif what == "few_needle":
        idx = np.argwhere(lab == 1)
        lab[lab == 1] = 0
        for s, r, a in idx[:: len(idx) // 10][:10]:
            lab[s, r, a] = 1
    rec = _run(geo, lab)
    f = int(rec["flags"])
    if what == "no_layers":
        assert f == F_NEEDLE_FOUND and np.isfinite(rec["tip_row"])
        assert np.isnan(rec["ilm_median_z_m"])
    else:
        assert not f & F_NEEDLE_FOUND and rec["tip_slice"] == -1
        assert np.isnan(rec["tip_row"]) and np.isnan(rec["tip_z_m"])
    assert not f & F_LAYERS_FOUND
    for k in ("ilm_row", "rpe_row", "rel_depth", "target_z_m", "dist_m", "thickness_m"):
        assert np.isnan(rec[k]), k
    if what == "no_needle":
        assert np.isfinite(rec["ilm_median_z_m"])  # motion compensation still gets the ILM


@pytest.mark.parametrize(
    "lab, kw",
    [
        (np.zeros((5, 1024, 1000), np.int16), {}),
        (np.zeros((4, 1024, 1000), np.uint8), {}),
        (np.zeros((5, 1024), np.uint8), {}),
        ("labels", {}),
        (np.zeros((5, 256, 250), np.uint8), {"row_scale": 8, "col_scale": 8}),
        (np.zeros((5, 256, 250), np.uint8), {"row_scale": 0.5}),
        (np.zeros((5, 1024, 1000), np.uint8)[:, :, ::-1], {}),
        (np.zeros((5, 256, 250), np.uint8), {"row_scale": 4, "col_scale": 4, "intensities": np.zeros((5, 256, 250), np.uint8)}),
        (np.zeros((5, 256, 250), np.uint8), {"row_scale": 4, "col_scale": 4, "intensities": np.zeros((5, 1024, 1000), np.int32)}),
    ],
)
def test_bad_input_is_flagged_never_raises(geo, lab, kw):
    rec = _run(geo, lab, **kw)
    assert int(rec["flags"]) == F_BAD_INPUT and np.isnan(rec["tip_row"]) and geo.last_error


@pytest.mark.parametrize("scale", [2, 4])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_coarse_labels_with_full_res_intensities(geo, scale, dtype):
    errs = []
    for seed in range(3):
        c = synth_case(seed=20 + seed, noise=0.15)
        lab = pool_labels(c.labels, scale, scale)  # the segmenter's convention
        img = c.image if dtype == np.uint8 else (c.image / np.float32(255)).astype(np.float32)
        rec = _run(geo, lab, intensities=img, row_scale=scale, col_scale=scale)
        assert int(rec["flags"]) & F_NEEDLE_FOUND and int(rec["flags"]) & F_LAYERS_FOUND
        assert geo.diagnostics()["tip_refined"]
        i = int(round(c.tip_ascan))
        errs.append([rec["tip_ascan"] - c.tip_ascan, rec["tip_row"] - c.tip_row,
                     rec["ilm_row"] - np.round(c.ilm[c.tip_slice, i])])
    e = np.abs(np.array(errs))
    assert e[:, 0].max() < 2.0 and e[:, 1].max() < 2.5, e  # full-res pixels, not label pixels
    assert e[:, 2].max() < 2.0, e


def test_needle_seen_in_some_slices_only(geo):
    # axis offset to the outer slice: only slices 3 and 4 see the needle; the tip is taken in slice 4
    c = synth_case(seed=30, centre_slice_offset=2.0, radius_um=40)
    rec = _run(geo, c.labels)
    seen = [s for s in range(5) if (c.labels[s] == 1).any()]
    assert seen == [3, 4] and rec["tip_slice"] == 4 == c.tip_slice
    assert abs(rec["tip_ascan"] - c.tip_ascan) < 1.5


def test_flipped_scene_and_outliers(geo):
    c = synth_case(seed=31, flip=True)
    lab = c.labels.copy()
    rng = np.random.default_rng(0)
    for _ in range(150):  # stray needle labels far from the line, above the layers
        s, a = rng.integers(0, 5), rng.integers(0, 1000)
        r = rng.integers(0, 100)
        lab[s, r, a] = 1
    rec = _run(geo, lab)
    assert rec["tip_slice"] == c.tip_slice
    assert abs(rec["tip_ascan"] - c.tip_ascan) < 1.5 and abs(rec["tip_row"] - c.tip_row) < 1.5
    assert rec["n_inliers"] < rec["n_needle_points"]


def test_inpainting_beats_navier_stokes_under_the_shadow(geo):
    pytest.importorskip("cv2")
    from retinject.rt.geometry.reference import ns_inpaint_ref

    mine, ns = [], []
    for seed in range(4):
        c = synth_case(seed=40 + seed, dent_rows=0.0, depth_rows=30)
        _run(geo, c.labels)
        for k, truth in ((0, c.ilm), (1, c.rpe)):
            obs = geo.rows[1 + k, :, :1000]
            gap = ~np.isfinite(obs)
            mine.append(np.abs(geo.filled[k, :, :1000] - truth)[gap].mean())
            ns.append(np.abs(ns_inpaint_ref(obs) - truth)[gap].mean())
    assert np.mean(mine) < np.mean(ns), (mine, ns)


def test_deterministic(geo):
    c = synth_case(seed=50)
    a = _run(geo, c.labels)
    b = _run(geo, c.labels)
    assert a.tobytes() == b.tobytes()


def test_other_scan_size():
    g = ScanGeometry(3, 300, 240)
    geo = Geometry(g, CFG)
    c = synth_case(g, seed=2, radius_um=40)
    rec = _run(geo, c.labels)
    assert int(rec["flags"]) & F_NEEDLE_FOUND and rec["tip_slice"] == c.tip_slice
    assert abs(rec["tip_ascan"] - c.tip_ascan) < 1.5


def test_shared_memory_view_record(geo):
    buf = np.zeros(3, ESTIMATE_DTYPE)
    c = synth_case(seed=51)
    geo.run(c.labels, buf[1:2].reshape(()))
    assert int(buf[1]["flags"]) & F_NEEDLE_FOUND and buf[0]["flags"] == 0 and buf[2]["flags"] == 0


def test_rpe_outlier_run_near_the_tip_is_rejected(geo):
    """A run of RPE labels 100 rows too shallow beside the tip (a bright band taken for the RPE) must not
    become the RPE at the tip: the robust fit flags it and the layer is filled from the true RPE around it."""
    c = synth_case(seed=11, depth_rows=50)
    lab = c.labels.copy()
    s, i = c.tip_slice, int(round(c.tip_ascan))
    # 12 A-scans of false RPE just right of the shadow, in every slice
    for ss in range(lab.shape[0]):
        for a in range(i + 2, i + 14):
            r = int(c.rpe[ss, a]) - 100
            lab[ss, r:r + 3, a] = 3
    rec = _run(geo, lab)
    assert int(rec["flags"]) & F_LAYERS_FOUND
    assert abs(rec["rpe_row"] - c.rpe[s, i]) < 3, (rec["rpe_row"], c.rpe[s, i])
    off = Geometry(GEOM, CFG.with_overrides({"geometry.rpe_outlier_rows": 0.0}))
    rec_off = _run(off, lab)
    assert abs(rec_off["rpe_row"] - c.rpe[s, i]) > 10  # without the rejection the outlier wins


def test_ilm_runs_far_above_the_fit_are_outliers():
    """Speckle or the needle taken for the ILM, above it in the vitreous: not the ILM (the needle only drags
    the ILM down)."""
    c = synth_case(seed=61, depth_rows=60)
    lab = c.labels.copy()
    s, a = c.tip_slice, int(round(c.tip_ascan))
    cols = np.arange(a + 5, a + 25)
    top = np.round(c.ilm[s, cols]).astype(int)
    lab[s, top - 60, cols] = 2  # a false ILM run 60 rows above the true one, just beyond the tip
    on = Geometry(GEOM, CFG)
    off = Geometry(GEOM, CFG.with_overrides({"geometry.ilm_outlier_rows": 0.0}))
    e_on, e_off = [], []
    for g, out in ((on, e_on), (off, e_off)):
        _run(g, lab)
        fill = g.filled[0][s, cols]
        out.append(float(np.max(np.abs(fill - c.ilm[s, cols]))))
    assert e_on[0] < 3 < 40 < e_off[0], (e_on, e_off)


def test_ilm_under_a_pressing_tip_is_at_the_tip():
    """The tip presses on the ILM (the retina dents before it is punctured): a tip a little below the ILM
    estimate is in contact, so the ILM under the tip is at the tip; in the needle's shadow the fill cannot see
    the dent (up to ilm_contact_um), observed coarse labels read it shallower (up to ilm_contact_observed_um)."""
    c = synth_case(seed=62, depth_rows=5, dent_rows=0.0)  # 5 rows = 16 um below the ILM
    s_, a = c.tip_slice, int(round(c.tip_ascan))
    g = Geometry(GEOM, CFG)
    off = Geometry(GEOM, CFG.with_overrides({"geometry.ilm_contact_um": 0.0, "geometry.ilm_contact_observed_um": 0.0}))
    shadowed = c.labels.copy()
    blk = shadowed[s_, :, a - 6:a + 7]
    blk[blk == 2] = 0  # the ILM under the tip hidden, as in the needle's shadow
    coarse = pool_labels(c.labels, 4, 4)
    kw4 = {"row_scale": 4.0, "col_scale": 4.0, "intensities": c.image}
    for lab, kw, inpainted in ((coarse, kw4, False), (shadowed, {}, True)):
        rec = _run(g, lab, **kw)
        assert bool(int(rec["flags"]) & F_ILM_INPAINTED) is inpainted
        assert rec["ilm_row"] == pytest.approx(rec["tip_row"]) and rec["rel_depth"] == pytest.approx(0.0, abs=1e-9)
        r2 = _run(off, lab, **kw)
        assert r2["ilm_row"] < r2["tip_row"] - 3  # without the rule: the tip looks inside
    r_full = _run(g, c.labels)  # observed at full resolution: no quantization to compensate, the labels stand
    assert not int(r_full["flags"]) & F_ILM_INPAINTED and r_full["ilm_row"] < r_full["tip_row"] - 3
    deep = synth_case(seed=62, depth_rows=60, dent_rows=0.0)  # well inside (200 um): no contact, the ILM stands
    assert _run(g, deep.labels)["rel_depth"] > 0.2


def test_layer_labels_in_the_needle_shadow_are_dropped():
    """Under the needle the tissue signal is attenuated and a segmenter's ILM labels there are the least
    reliable (here: 12 rows too deep under the whole shaft). Labels below the needle top in the same A-scan whose
    edge the intensities do not show (the shadow is dark) are dropped and the ILM under the tip is filled from the
    unshadowed data."""
    c = synth_case(seed=63, depth_rows=-30, dent_rows=0.0)  # tip 30 rows above the ILM
    lab = c.labels.copy()
    s, a = c.tip_slice, int(round(c.tip_ascan))
    n = 0
    for ss in range(lab.shape[0]):
        for col in np.flatnonzero(c.shadow[ss]):
            il = int(round(c.ilm[ss, col]))
            if c.needle_top[ss, col] < il:
                lab[ss, il + 12:il + 15, col] = 2  # a false ILM in the shadow
                n += 1
    assert n > 500
    on = _run(Geometry(GEOM, CFG), lab, intensities=c.image)
    off = _run(Geometry(GEOM, CFG.with_overrides({"geometry.drop_shadowed_layers": False})), lab, intensities=c.image)
    assert abs(on["ilm_row"] - c.ilm[s, a]) < 1.0, on["ilm_row"] - c.ilm[s, a]
    assert abs(off["ilm_row"] - c.ilm[s, a]) > 8.0  # kept, the false labels become the ILM at the tip
    # labels alone (an annotation): what is labelled is what the annotator saw, and it is kept
    alone = _run(Geometry(GEOM, CFG), lab)
    assert abs(alone["ilm_row"] - c.ilm[s, a]) > 8.0


def test_layers_seen_below_the_needle_end_are_kept():
    """Where the needle is thin (its end, geometry.thin_end_um) the layers below it are seen: a shadowed label
    whose edge the intensities show is kept. Here the RPE is pressed 14 rows down under the tip, visible under the needle's last
    A-scans and labelled there, and not labelled beyond the tip: filled from elsewhere it would be off."""
    c = synth_case(seed=5, depth_rows=70, dent_rows=0.0)
    s, a = c.tip_slice, int(round(c.tip_ascan))
    lab, img = c.labels.copy(), c.image.copy()
    ns, nr, na = lab.shape
    for ss in range(ns):
        lab[ss, :, a + 1:] = np.where(lab[ss, :, a + 1:] == 3, 0, lab[ss, :, a + 1:])  # no RPE beyond the tip
        for col in range(a - 15, a + 1):
            if np.isfinite(c.needle_top[ss, col]):
                r = int(round(c.rpe[ss, col])) + 14
                lab[ss, r:r + 3, col] = 3
                img[ss, r - 20:r, col] = 60
                img[ss, r:r + 12, col] = 220  # the RPE's bright band, seen below the needle's end
    geo = Geometry(GEOM, CFG.with_overrides({"geometry.thin_end_um": 60.0}))
    rec = _run(geo, lab, intensities=img)
    assert abs(rec["rpe_row"] - (c.rpe[s, a] + 14)) < 2.0, rec["rpe_row"] - c.rpe[s, a]
    assert not int(rec["flags"]) & F_RPE_INPAINTED
    assert int(_run(Geometry(GEOM, CFG), lab, intensities=img)["flags"]) & F_RPE_INPAINTED  # off by default
    dark = img.copy()
    for ss in range(ns):
        for col in range(a - 15, a + 1):
            if np.isfinite(c.needle_top[ss, col]):
                dark[ss, int(c.needle_top[ss, col]) + 5:, col] = 6  # the same labels in a dark shadow: not seen
    rec = _run(geo, lab, intensities=dark)
    assert int(rec["flags"]) & F_RPE_INPAINTED


def test_ilm_refined_on_intensities_minus_the_edge_offset():
    """With coarse labels the ILM is refined on the full-resolution A-scans: the strongest dark-to-bright edge
    minus ``ilm_edge_offset_rows`` (the synthetic scene's ILM is a sharp bright band: its edge lag is 0)."""
    c = synth_case(seed=63, depth_rows=-30, dent_rows=0.0)
    s, a = c.tip_slice, int(round(c.tip_ascan))
    coarse = pool_labels(c.labels, 4, 4)
    kw = {"row_scale": 4.0, "col_scale": 4.0, "intensities": c.image}
    err = {}
    for off, ref in ((0.0, True), (1.45, True), (0.0, False)):
        g = Geometry(GEOM, CFG.with_overrides({"geometry.ilm_edge_offset_rows": off, "geometry.refine_ilm": ref,
                                               "geometry.ilm_contact_observed_um": 0.0}))
        err[off, ref] = float(_run(g, coarse, **kw)["ilm_row"] - c.ilm[s, a])
        n_ref = g.diagnostics()["refined_points"][1]
        hw_c = int(np.ceil(CFG.geometry.ilm_refine_halfwidth_um / (4 * LAT * 1e6)))
        assert (100 < n_ref <= 5 * (2 * hw_c + 1)) if ref else n_ref == 0  # only the label columns near the tip
    assert abs(err[0.0, True]) < 0.5
    assert err[1.45, True] == pytest.approx(err[0.0, True] - 1.45, abs=0.1)  # (unrefined columns far away)
    assert abs(err[0.0, False]) > 2 * abs(err[0.0, True])  # the label pixel centre alone is coarser
