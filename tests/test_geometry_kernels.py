"""Each geometry kernel against its slow NumPy reference (retinject.rt.geometry.reference)."""
import numpy as np
import pytest

from retinject.config import load_config
from retinject.vocab.estimate import ESTIMATE_DTYPE
from retinject.rt.geometry import inpaint, ransac, reference as R, surfaces, tip
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import synth_case
from retinject.vocab.scan import ScanGeometry

CFG = load_config()
SMALL = ScanGeometry(5, 200, 160)


def _random_bands(rng, shape):
    lab = np.zeros(shape, np.uint8)
    ns, nr, nc = shape
    for s in range(ns):
        for k in (1, 2, 3):
            cols = rng.random(nc) < rng.uniform(0.2, 1.0)
            r0 = rng.integers(0, nr - 3, nc)
            for c in np.flatnonzero(cols):
                lab[s, r0[c] : r0[c] + rng.integers(1, 4), c] = k
    lab[rng.random(shape) < 0.002] = rng.integers(1, 4)  # speckle of stray labels
    return lab


@pytest.mark.parametrize("shape", [(5, 1024, 1000), (5, 256, 250), (3, 37, 61), (1, 16, 8), (5, 64, 129)])
def test_first_occurrence_matches_reference(shape):
    rng = np.random.default_rng(sum(shape))
    lab = _random_bands(rng, shape)
    first = np.zeros((4, shape[0], shape[2]), np.int32)
    blk = np.zeros(512, np.int64)
    surfaces.first_occurrence(lab, first, blk)
    np.testing.assert_array_equal(first[1:], R.first_occurrence_ref(lab))


def test_first_occurrence_ignores_values_above_3_and_empty():
    lab = np.zeros((2, 40, 24), np.uint8)
    lab[0, 5, 3] = 7
    lab[0, 9, 3] = 2
    first = np.zeros((4, 2, 24), np.int32)
    surfaces.first_occurrence(lab, first, np.zeros(512, np.int64))
    assert first[2, 0, 3] == 9 and (first[1] == -1).all() and (first[3] == -1).all()
    assert (first[1:, 1] == -1).all()


def test_refine_rows_matches_reference():
    c = synth_case(SMALL, seed=4, radius_um=60)
    lab = np.ascontiguousarray(c.labels[:, ::4, ::4])
    first = np.zeros((4, 5, 40), np.int32)
    surfaces.first_occurrence(lab, first, np.zeros(512, np.int64))
    for k in (1, 2, 3):
        coarse = np.zeros((5, 40))
        surfaces.coarse_rows(first[k], 4.0, coarse)
        np.testing.assert_allclose(coarse, R.coarse_rows_ref(first[k], 4.0))
        out = np.zeros((5, 40))
        surfaces.refine_rows(c.image, coarse, 4.0, 4.0, 3.0, 2, 12.0, 4, 0.0, out, np.zeros(c.image.shape[1]))
        ref = R.refine_rows_ref(c.image, coarse, 4.0, 4.0, 3.0, 2, 12.0, 4)
        np.testing.assert_allclose(out, ref, atol=1e-9)


def test_refinement_recovers_full_res_surface_from_coarse_labels():
    c = synth_case(SMALL, seed=5, needle=False, noise=0.1)
    lab = np.ascontiguousarray(c.labels[:, ::4, ::4])
    first = np.zeros((4, 5, 40), np.int32)
    surfaces.first_occurrence(lab, first, np.zeros(512, np.int64))
    coarse = np.zeros((5, 40))
    surfaces.coarse_rows(first[2], 4.0, coarse)
    out = np.zeros((5, 40))
    surfaces.refine_rows(c.image, coarse, 4.0, 4.0, 3.0, 2, 12.0, 4, 0.0, out, np.zeros(c.image.shape[1]))
    truth = np.round(c.ilm[:, 1::4][:, :40])  # label column c covers A-scans 4c..4c+3
    assert np.nanmedian(np.abs(coarse - truth)) > 0.9  # quantised
    assert np.nanmedian(np.abs(out - truth)) < 0.6


def _needle_points(rng, n=400, n_out=80):
    t = rng.uniform(0, 1e-3, n)
    d = np.array([np.cos(0.8), 0.0, np.sin(0.8)])
    p = np.array([1e-3, 0.0, 5e-4]) + t[:, None] * d + rng.normal(0, 2e-6, (n, 3)) * [1, 0, 1]
    out = np.stack([rng.uniform(0, 4e-3, n_out), np.zeros(n_out), rng.uniform(0, 3e-3, n_out)], 1)
    pts = np.vstack([p, out])
    return pts[rng.permutation(len(pts))], d


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_matches_reference_and_finds_the_line(seed):
    rng = np.random.default_rng(seed)
    pts, d = _needle_points(rng)
    n = len(pts)
    mask = np.zeros(n, np.uint8)
    line = np.zeros(6)
    st = np.zeros(1, np.uint64)
    thr = 10e-6
    k = ransac.ransac_line(pts, n, 64, thr, 40e-6, 7 + seed, 256, st, mask, line)
    kr, mr, cr, dr = R.ransac_line_ref(pts, 64, thr, 40e-6, 7 + seed, 256)
    assert k == kr and k >= 390
    np.testing.assert_array_equal(mask.astype(bool), mr)
    np.testing.assert_allclose(line[3:], dr, atol=1e-9)
    np.testing.assert_allclose(line[:3], cr, atol=1e-12)
    assert abs(abs(line[3:] @ d) - 1) < 1e-4 and line[5] > 0  # oriented deeper


def test_ransac_deterministic_per_seed_and_degenerate_inputs():
    rng = np.random.default_rng(3)
    pts, _ = _needle_points(rng, 200, 200)
    n = len(pts)
    res = []
    for seed in (5, 5, 6):
        mask = np.zeros(n, np.uint8)
        line = np.zeros(6)
        k = ransac.ransac_line(pts, n, 16, 5e-6, 10e-6, seed, 64, np.zeros(1, np.uint64), mask, line)
        res.append((k, mask.copy(), line.copy()))
    assert res[0][0] == res[1][0] and (res[0][1] == res[1][1]).all() and (res[0][2] == res[1][2]).all()
    for pts2 in (np.zeros((0, 3)), np.zeros((1, 3)), np.zeros((50, 3))):  # empty, one point, all identical
        m = np.zeros(max(len(pts2), 1), np.uint8)
        line = np.zeros(6)
        assert ransac.ransac_line(pts2, len(pts2), 32, 1e-6, 1e-6, 1, 64, np.zeros(1, np.uint64), m, line) == 0
        assert np.isnan(line).all()


def test_tip_candidates_and_selection_match_reference():
    geo = Geometry(ScanGeometry(), CFG)
    for seed, off in ((0, 0.0), (1, 0.7), (2, -1.3)):
        c = synth_case(seed=seed, centre_slice_offset=off)
        rec = np.zeros((), ESTIMATE_DTYPE)
        geo.run(c.labels, rec)
        n = int(rec["n_needle_points"])
        pts, pt_s, pt_c = geo.pts[:n], geo.pt_s[:n], geo.pt_c[:n]
        m = geo.mask[:n].astype(bool)
        ax = SMALL.spacing.axial_m
        s_ref, tip_ref = R.tip_ref(pts, pt_s, pt_c, m, geo.line[:3], geo.line[3:], 5, 12, 5,
                                   thr=CFG.geometry.ransac_threshold_rows * ax,
                                   max_offset=CFG.geometry.tip_slice_offset_rows * ax,
                                   min_ext_m=CFG.geometry.tip_max_gap_ascans * SMALL.spacing.lateral_m)
        assert s_ref == int(rec["tip_slice"]) == c.tip_slice
        np.testing.assert_allclose([rec["tip_ascan"], rec["tip_row"]],
                                   [tip_ref[0] / SMALL.spacing.lateral_m, tip_ref[2] / SMALL.spacing.axial_m], atol=1e-6)


def test_refine_tip_end_finds_the_step():
    img = np.zeros((1, 60, 80), np.uint8)
    # bright 3-row band along a 45-degree-ish line ending at A-scan 50
    for a in range(0, 51):
        r = 5 + int(round(a * 0.8))
        img[0, r : r + 4, a] = 250
    img[0, :, 51:] = np.maximum(img[0, :, 51:], 60)
    ua, ur = 1 / np.hypot(1, 0.8), 0.8 / np.hypot(1, 0.8)
    prof = np.zeros(64)
    a0, r0 = 44.0, 5 + 44 * 0.8  # coarse tip 6 A-scans short
    sh = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 12, 3, 3, 2, 20.0, prof)
    assert abs(a0 + sh * ua - 50.0) < 1.0
    flat = np.full((1, 60, 80), 100, np.uint8)  # no step: refused
    assert np.isnan(tip.refine_tip_end(flat, 0, a0, r0, ua, ur, 12, 3, 3, 2, 20.0, prof))


def test_refine_tip_end_follows_the_shadow_where_the_band_has_no_contrast():
    """In tissue the retina beyond the tip is as bright as the needle's top echo; the needle's shadow (dark
    below the needle, tissue beyond its tip) still ends at the tip."""
    rng = np.random.default_rng(3)
    img = rng.integers(90, 170, size=(1, 120, 120)).astype(np.uint8)  # speckled tissue everywhere
    for a in range(0, 81):
        r = 10 + int(round(a * 0.8))
        img[0, r:r + 3, a] = rng.integers(90, 170, size=3)  # the needle's top echo: no brighter than the tissue
        img[0, r + 3:, a] = rng.integers(0, 40, size=117 - r)  # its shadow
    ua, ur = 1 / np.hypot(1, 0.8), 0.8 / np.hypot(1, 0.8)
    prof = np.zeros(256)
    a0, r0 = 70.0, 10 + 70 * 0.8  # coarse tip 10 A-scans short
    sh = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 24, 3, 3, 2, 20.0, prof, 30, 1.0)
    assert abs(a0 + sh * ua - 80.0) < 1.5
    band_only = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 24, 3, 3, 2, 20.0, prof)
    assert np.isnan(band_only) or abs(a0 + band_only * ua - 80.0) > 1.5  # the band alone does not find it


def test_refine_tip_end_finds_where_the_thin_ends_shadow_rise_ends():
    """In tissue (the retina beyond the tip as bright as the needle's top echo) the needle's thin end shadows
    less and less towards its point: the shadow rises over the last ``ramp`` A-scans and ends at the tip. With
    that rise modelled (``clear`` samples) the end is put where the rise ends; the old step rule finds its
    middle, short of the tip."""
    rng = np.random.default_rng(4)
    ua, ur = 1 / np.hypot(1, 0.8), 0.8 / np.hypot(1, 0.8)
    prof = np.zeros(256)
    clear = int(np.ceil(15 / ua))  # up to 15 A-scans, in samples along the line
    for ramp in (0, 6, 10, 14):
        img = rng.integers(110, 150, size=(1, 140, 140)).astype(np.float64)  # speckled tissue
        for a in range(0, 81):
            r = 10 + int(round(a * 0.8))
            img[0, r:r + 3, a] = rng.integers(110, 150, size=3)  # the top echo: no brighter than the tissue
            f = 1.0 if ramp == 0 or a <= 80 - ramp else (80 - a) / ramp  # shadow strength, none at the point
            img[0, r + 3:, a] *= 1.0 - 0.85 * f
        img = img.astype(np.uint8)
        a0, r0 = 72.0, 10 + 72 * 0.8
        sh = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 30, 3, 3, 4, 20.0, prof, 30, 1.0, clear, 0.85)
        assert abs(a0 + sh * ua - 80.0) < 2.0, (ramp, a0 + sh * ua)  # (8 um: a 15 % short threshold on the rise)
        if ramp >= 6:
            old = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 30, 3, 3, 4, 20.0, prof, 30, 1.0)
            assert 80.0 - (a0 + old * ua) > abs(a0 + sh * ua - 80.0) + 1.0, (ramp, a0 + old * ua, a0 + sh * ua)


def test_refine_tip_end_takes_the_first_strong_step_not_a_layer_beyond():
    """Beyond the tip the line runs on through the retina's layers: a bright NFL (a small drop from the saturated
    echo) and then a dark layer (a larger drop). The needle's end is the first strong step from the shaft."""
    rng = np.random.default_rng(5)
    img = rng.integers(0, 20, size=(1, 140, 140)).astype(np.uint8)
    for a in range(0, 140):
        r = 10 + int(round(a * 0.8))
        if r + 3 > 140:
            break
        level = 255 if a <= 80 else (185 if a <= 92 else 70)  # echo to A-scan 80, bright NFL, darker layer
        img[0, r:r + 3, a] = level
    ua, ur = 1 / np.hypot(1, 0.8), 0.8 / np.hypot(1, 0.8)
    prof = np.zeros(256)
    a0, r0 = 76.0, 10 + 76 * 0.8
    first = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 30, 3, 3, 4, 20.0, prof, 0, 0.0, 0, 0.85, 0.5)
    assert abs(a0 + first * ua - 80.0) < 1.0, a0 + first * ua
    strongest = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 30, 3, 3, 4, 20.0, prof)
    assert abs(a0 + strongest * ua - 92.0) < 1.0, a0 + strongest * ua  # the old rule: the layer beyond


def test_fit_surface_fill_and_despike_match_reference():
    rng = np.random.default_rng(0)
    for nc, nk in ((1000, 16), (250, 16), (40, 8)):
        x = np.arange(nc)
        rows = 200 + 0.05 * x + 20 * np.sin(x / nc * 5)[None, :] + np.arange(5)[:, None] * 0.7 + rng.normal(0, 0.5, (5, nc))
        rows[rng.random((5, nc)) < 0.2] = np.nan
        rows[1:4, nc // 3 : nc // 2] = np.nan  # shadow
        rows[2, nc // 5] += 40  # spike
        r1 = rows.copy()
        inpaint.despike(r1, 5, nc, 15.0)
        r2 = R.despike_ref(rows, 15.0)
        np.testing.assert_array_equal(np.isnan(r1), np.isnan(r2))
        nb = nk + 3
        A, rhs, coef, bb = np.zeros((2 * nb, 2 * nb)), np.zeros(2 * nb), np.zeros(2 * nb), np.zeros(4)
        fit = np.zeros((5, nc))
        assert inpaint.fit_surface(r1, 5, nc, nk, 0.05, 4.0, 3, A, rhs, coef, bb, fit) > 0
        np.testing.assert_allclose(fit, R.fit_surface_ref(r1, nk, 0.05, 4.0, 3), atol=1e-7)
        out = np.zeros((5, nc))
        inpaint.fill_gaps(r1, fit, 5, nc, 4e-6, 25e-6, 200e-6, 3, out)
        np.testing.assert_allclose(out, R.fill_gaps_ref(r1, fit, 4e-6, 25e-6, 200e-6), atol=1e-9)
        assert np.isfinite(out).all()


def test_quickselect_and_nearest_observed():
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 10, 1001, 4000):
        v = rng.normal(size=n)
        v[: n // 3] = 1.0  # duplicates
        assert inpaint.quickselect_median(v.copy(), n) == pytest.approx(np.median(v))
    assert np.isnan(inpaint.quickselect_median(np.zeros(3), 0))
    rows = np.full((5, 100), np.nan)
    rows[4, 90] = 1.0
    rows[0, 10] = 1.0
    d = inpaint.nearest_observed_m(rows, 5, 100, 2, 50.0, 1.0, 4e-6, 25e-6)
    assert d == pytest.approx(min(np.hypot(40 * 4e-6, 2 * 25e-6), np.hypot(40 * 4e-6, 2 * 25e-6)))
    assert inpaint.nearest_observed_m(np.full((5, 10), np.nan), 5, 10, 0, 0.0, 1.0, 4e-6, 25e-6) == np.inf


@pytest.mark.parametrize("seed,flip,scale", [(0, False, 1), (1, True, 1), (2, False, 4), (3, True, 4)])
def test_whole_chain_matches_reference(seed, flip, scale):
    geo = Geometry(ScanGeometry(), CFG)
    c = synth_case(seed=seed, flip=flip)
    lab = np.ascontiguousarray(c.labels[:, ::scale, ::scale]) if scale > 1 else c.labels
    rec = np.zeros((), ESTIMATE_DTYPE)
    geo.run(lab, rec, row_scale=scale, col_scale=scale)
    ref = R.chain_ref(lab, geo.geom, CFG.geometry, row_scale=scale, col_scale=scale)
    assert ref["needle_found"] and int(rec["tip_slice"]) == ref["tip_slice"]
    for k in ("tip_ascan", "tip_row", "ilm_row", "rpe_row", "rel_depth"):
        assert float(rec[k]) == pytest.approx(ref[k], abs=1e-6), k
    assert int(rec["n_inliers"]) == ref["n_inliers"]
    assert float(rec["ilm_median_z_m"]) == pytest.approx(ref["ilm_median_row"] * geo.geom.spacing.axial_m)


def test_first_occurrence_thick_bands_and_slice_boundary():
    """Identical words in consecutive rows are skipped; a word equal to the previous slice's last row is not."""
    lab = np.zeros((3, 32, 64), np.uint8)
    lab[0, 10:16, :] = 2  # thick band
    lab[0, 31, 8:16] = 3  # last row of slice 0 ...
    lab[1, 0, 8:16] = 3  # ... equals row 0 of slice 1
    lab[2, 5:9, 3:40] = 1
    first = np.zeros((4, 3, 64), np.int32)
    surfaces.first_occurrence(lab, first, np.zeros(512, np.int64))
    np.testing.assert_array_equal(first[1:], R.first_occurrence_ref(lab))
    assert (first[3, 1, 8:16] == 0).all() and (first[2, 0] == 10).all()


def test_refine_tip_end_longer_smoothing_resists_speckle():
    """Speckled tissue (exponential intensities) around a needle whose echo is barely brighter than the retina
    and whose shadow is partial: a step judged on 2 samples either side is taken by speckle along the line
    beyond the tip; judged on 8 (``geometry.tip_smooth_px``) it finds the end."""
    ua, ur = 1 / np.hypot(1, 0.8), 0.8 / np.hypot(1, 0.8)
    prof = np.zeros(512)
    a0, r0 = 92.0, 10 + 92 * 0.8  # coarse tip 8 A-scans short of the true end at A-scan 100
    err = {2: [], 8: []}
    for seed in range(40):
        rng = np.random.default_rng(seed)
        img = rng.gamma(1.0, 60.0, size=(1, 160, 160))
        for a in range(0, 101):
            r = 10 + int(round(a * 0.8))
            img[0, r:r + 3, a] = rng.gamma(4.0, 25.0, size=3)  # the top echo, mean 100
            img[0, r + 3:, a] *= 0.3  # the shadow
        img = img.clip(0, 255).astype(np.uint8)
        for sm in err:
            sh = tip.refine_tip_end(img, 0, a0, r0, ua, ur, 40, 3, 3, sm, 20.0, prof, 30, 1.0)
            err[sm].append(abs(a0 + sh * ua - 100.0) if np.isfinite(sh) else np.inf)
    e2, e8 = np.array(err[2]), np.array(err[8])
    assert np.median(e8) < 1.5 and (e8 > 5).sum() <= 4, e8
    assert (e2 > 5).sum() >= 15, e2  # the short step is fooled on many of the same frames


def test_restore_continuous_gives_back_runs_that_continue_the_layer_only():
    """A dropped run that continues the kept layer (steps <= step rows) is restored inside the window; a run
    entered by a jump, one outside the window, one across a gap wider than max_gap, and one on the needle line
    stay dropped."""
    nc = 60
    snap = np.full((2, nc), np.nan)
    snap[0, :] = 100.0 + 0.5 * np.arange(nc)  # a smooth layer
    snap[0, 30:40] += np.linspace(0.0, 18.0, 10)  # pressed down near the tip: steps of 2 rows
    snap[0, 40:45] = 180.0  # a false band entered by a 50-row jump
    snap[1, :] = 50.0
    snap[1, 20:26] = np.nan  # a gap of 6 columns
    rows = snap.copy()
    rows[0, 30:45] = np.nan  # what an outlier test dropped
    rows[0, 5:8] = np.nan  # dropped outside the window
    rows[1, 26:32] = np.nan  # dropped beyond the gap (the kept run on its right starts at 32)
    rows[1, 32:] = np.nan
    line_c0, line_dr = 0.0, 0.0  # a needle line far above everything
    n = inpaint.restore_continuous(rows, snap, 2, nc, 10, 50, 15.0, 3, line_c0, line_dr, 5.0, 45.0)
    assert np.array_equal(rows[0, 30:40], snap[0, 30:40])  # the press: back
    assert np.isnan(rows[0, 40:45]).all() and np.isnan(rows[0, 5:8]).all()
    assert np.isnan(rows[1, 26:]).all()  # nothing kept within 3 columns of them
    assert n == 10
    # on the needle line (row = 100 + 0.5 c, the layer itself here): a label there is the needle, not restored
    rows2 = snap.copy()
    rows2[0, 30:40] = np.nan
    assert inpaint.restore_continuous(rows2, snap, 1, nc, 10, 50, 15.0, 3, 100.0, 0.5, 5.0, 45.0) == 0
    # an empty window or NaN-only input restores nothing and does not fail
    assert inpaint.restore_continuous(rows.copy(), snap, 2, nc, 50, 10, 15.0, 3, 0.0, 0.0, 5.0, 45.0) == 0
    nan = np.full((2, nc), np.nan)
    assert inpaint.restore_continuous(nan.copy(), nan, 2, nc, 0, nc, 15.0, 3, 0.0, 0.0, 5.0, 45.0) == 0


def test_direction_by_slice_is_not_tilted_by_slices_at_different_heights():
    """Two slices see parallel generators 10 um apart; the lower one runs 200 um further (the other stops at the
    ILM crossing). Pooled about one centroid the direction tilts; about each slice's own centroid it is exact."""
    ang = np.deg2rad(45.0)
    u = np.array([np.cos(ang), 0.0, np.sin(ang)])
    nrm = np.array([-np.sin(ang), 0.0, np.cos(ang)])
    t0 = np.linspace(0.0, 400e-6, 80)
    t1 = np.linspace(0.0, 600e-6, 120)
    pts = np.vstack([t0[:, None] * u, t1[:, None] * u + 10e-6 * nrm])
    pt_s = np.r_[np.zeros(80, np.int32), np.ones(120, np.int32)]
    mask = np.ones(len(pts), np.uint8)
    line = np.zeros(6)
    assert ransac.fit_line_lsq(pts, len(pts), mask, line) >= 2
    pooled = np.degrees(np.arctan2(line[5], line[3]))
    acc = np.zeros((2, 8))
    assert ransac.refit_direction_by_slice(pts, pt_s, len(pts), mask, 2, line, acc) == 2
    assert abs(pooled - 45.0) > 0.3
    assert np.degrees(np.arctan2(line[5], line[3])) == pytest.approx(45.0, abs=1e-9)
    assert line[4] == 0.0 and line[3] > 0.0
    d = R.slice_direction_ref(pts, pt_s, np.array([1.0, 0.0, 1.0]))
    assert d == pytest.approx(line[3:6], abs=1e-12)
    # no slice with two inliers: the direction is left alone
    line2 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    one = np.zeros(len(pts), np.uint8)
    one[0] = 1
    assert ransac.refit_direction_by_slice(pts, pt_s, len(pts), one, 2, line2, acc) == 0
    assert line2[3] == 1.0 and line2[5] == 0.0
