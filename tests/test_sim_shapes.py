"""The simulator produces the shapes of the real annotations (DESIGN.md sec. 6, issue 15) often enough to train and
test on, its appearance parameters stay in their ranges, and bad parameters are refused."""
import math

import numpy as np
import pytest

from retinject.drivers.sim.oct_render import NO_NEEDLE, Appearance, OctRenderer, _profile
from retinject.drivers.sim.tissue import EyeParams, Tissue
from retinject.vocab.scan import LABEL_ILM, LABEL_NEEDLE, LABEL_RPE, ScanGeometry

G = ScanGeometry()
U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])


def _layers(t):
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    return ilm, rpe


def _insert(t, rel, speed=0.3e-3, dt=0.02):
    """Drive the needle along its axis to relative depth ``rel`` of the rest retina; returns the tip."""
    s_end = t.travel_to_rel_depth(rel)
    n = int(s_end / speed / dt) + 1
    for k in range(n + 1):
        ts = min(k * dt, s_end / speed)
        tip = t.tip0_xyz_m + U45 * speed * ts
        t.advance(ts, tip)
    return tip


@pytest.fixture(scope="module")
def eyes():
    rng = np.random.default_rng(11)
    return [EyeParams.sample(rng) for _ in range(400)]


def test_thickness_tilt_and_position_cover_the_real_range(eyes):
    th, tilt400, full = [], [], []
    for p in eyes:
        ilm, rpe = _layers(Tissue(p, G))
        th.append(np.median(rpe - ilm))
        c = ilm[2]
        tilt400.append(max(abs(c[a + 400] - c[a]) for a in range(0, 600, 50)))
        full.append(abs(c[-1] - c[0]))
        assert ilm.min() >= 10 and rpe.max() <= 1024 - 80  # both layers stay in view
    q10, q50, q90 = np.percentile(th, [10, 50, 90])
    assert 125 <= q10 <= 140 and 142 <= q50 <= 154 and 162 <= q90 <= 180  # real: 133 / 148 / 172
    assert max(th) >= 190 and 0.02 <= np.mean(np.asarray(th) > 185) <= 0.12  # some swollen eyes, up to ~250
    assert max(th) <= 262
    assert max(full) >= 250 and np.percentile(full, 90) >= 120  # tilts up to ~250 rows and more across the scan
    assert max(tilt400) >= 150  # and steep over a few hundred A-scans


def test_needle_absent_in_one_or_two_slices(eyes):
    r = OctRenderer(G, needle_radius_m=55e-6)  # the default 110 um needle
    absent = []
    for p in eyes:
        t = Tissue(p, G)
        tip = t.tip0_xyz_m
        ntop = r.needle_rows(tip)
        absent.append(int((ntop == NO_NEEDLE).all(axis=1).sum()))
    absent = np.asarray(absent)
    assert absent.max() <= 2
    assert 0.4 <= np.mean(absent == 1) <= 0.75 and 0.15 <= np.mean(absent == 2) <= 0.45
    assert 0.15 <= absent.mean() / 5 <= 0.3  # real: the needle absent from ~20 % of slices


def test_deep_needle_with_the_ilm_hooked_onto_the_shaft():
    """Hooked eyes: at relative depth 0.7-1.0 the ILM meets the shaft where the needle entered, and the needle
    runs on tens of A-scans and rows past that crossing (the failure shape of issue 15)."""
    rng = np.random.default_rng(3)
    r = OctRenderer(G, seed=1)
    n_hooked = n_checked = 0
    for i in range(60):
        p = EyeParams.sample(rng)
        if p.residual_fraction < 0.6:
            continue
        n_hooked += 1
        t = Tissue(p, G)
        tip = _insert(t, rng.uniform(0.75, 0.95))
        gt = t.ground_truth()
        assert gt.punctured and gt.rel_depth >= 0.6
        ilm, _ = _layers(t)
        ntop = r.needle_rows(tip)
        s = gt.tip_slice
        a_tip = int(round(gt.tip_ascan))
        cols = np.arange(max(a_tip - 150, 0), a_tip + 1)
        gap = ntop[s, cols] - ilm[s, cols]  # needle top minus ILM: < 0 above the ILM, > 0 inside
        cross = cols[np.argmax(gap >= 0)]
        assert (gap >= 0).any()
        # hooked: the ILM reaches the shaft at the crossing (no gap of tissue between them)
        assert abs(ntop[s, cross] - ilm[s, cross]) <= 3
        assert a_tip - cross >= 20 and ntop[s, a_tip] - ilm[s, a_tip] >= 30  # the needle runs on past it
        n_checked += 1
    assert n_hooked >= 12 and n_checked == n_hooked  # ~35 % of eyes


def test_training_frames_hold_the_real_shapes():
    """Over simulated training frames: deep needles, layers split on both sides of the shadow, layers labelled
    below the needle's end, thin retina under the tip."""
    from retinject.tools.train.data import SimFrames

    sf = SimFrames(G, 21)
    deep = split = below_end = thin = n = 0
    for i in range(60):
        kind = ("deep", "inside", "trajectory")[i % 3]
        img, lab, tr = sf.next(kind)
        if tr.phase == "none":
            continue
        n += 1
        s = tr.tip_slice
        rel = (tr.tip_row - tr.ilm_row) / (tr.rpe_row - tr.ilm_row)
        deep += rel >= 0.7
        thin += (tr.rpe_row - tr.ilm_row) <= 115
        has = lambda c: (lab[s] == c).any(axis=0)
        needle = np.nonzero(has(LABEL_NEEDLE))[0]
        if needle.size == 0:
            continue
        a0, a1 = needle.min(), needle.max()
        ilm_cols = np.nonzero(has(LABEL_ILM))[0]
        # split: ILM labelled on both sides of the shadowed stretch (left of the shaft's entry and right of the tip)
        shadowed = np.setdiff1d(np.arange(a0, a1 - 15), ilm_cols)
        if shadowed.size > 30 and (ilm_cols < shadowed.min()).any() and (ilm_cols > shadowed.max()).any():
            split += 1
        # the RPE labelled under the needle's end (same A-scan, below the needle band)
        col = lab[s, :, a1]
        nrow = np.argmax(col == LABEL_NEEDLE)
        below_end += bool((col[nrow:] == LABEL_RPE).any())
    assert n >= 50
    assert deep / n >= 0.3
    assert split / n >= 0.25
    assert below_end / n >= 0.5
    assert thin >= 1


def test_partial_width_labels_leave_nothing_left_of_the_entry():
    rng = np.random.default_rng(8)
    p = EyeParams.sample(rng).replace(needle_y_m=0.0)
    t = Tissue(p, G)
    tip = _insert(t, 0.8)
    full = OctRenderer(G, seed=4)
    part = OctRenderer(G, seed=4, label_layers="from_entry")
    img1, lab1 = full.render(t, tip)
    img2, lab2 = part.render(t, tip)
    assert np.array_equal(img1, img2)
    ilm, _ = _layers(t)
    ntop = part.needle_rows(tip)
    for s in range(5):
        if (ntop[s] == NO_NEEDLE).all():
            assert np.array_equal(lab1[s], lab2[s])
            continue
        entry = int(np.argmax((ntop[s] != NO_NEEDLE) & (ntop[s] >= np.floor(ilm[s] + 0.5))))
        assert entry > 50
        assert not np.isin(lab2[s, :, :entry], (LABEL_ILM, LABEL_RPE)).any()
        assert np.array_equal(lab2[s, :, entry:], lab1[s, :, entry:])
        assert np.array_equal(lab2[s] == LABEL_NEEDLE, lab1[s] == LABEL_NEEDLE)
        assert np.isin(lab1[s, :, :entry], (LABEL_ILM, LABEL_RPE)).any()  # the full labels do have them


def test_appearance_samples_stay_in_range_and_look_like_iOCT():
    rng = np.random.default_rng(0)
    aps = [Appearance.sample(rng) for _ in range(2000)]
    for f, (lo, hi) in Appearance.RANGES.items():
        v = np.array([getattr(a, f) for a in aps], float)
        assert v.min() >= lo and v.max() <= hi, f
        assert v.max() > v.min(), f  # every parameter is randomised
    echo = np.array([a.needle_echo_rows for a in aps])
    assert 11 <= echo.mean() <= 13 and echo.min() >= 6 and echo.max() <= 20
    # the needle saturates the display in most frames
    sat = np.mean([a.snr_db + a.gain_db + a.needle_db >= a.black_offset_db + a.display_range_db for a in aps])
    assert sat >= 0.85
    # the RPE is the brightest outer band: the ellipsoid zone above it always dimmer, and close
    rel = (np.arange(1536) + 0.5) / 512
    for a in aps[:200]:
        prof = _profile(rel, a)
        outer = (rel > 0.5) & (rel < 1.0)
        rpe = (rel >= 1.0) & (rel < 1.0 + a.rpe_width)
        assert prof[rpe].min() >= prof[outer].max() + 3.9
        assert a.ez_gap <= 0.1


def test_default_look_thick_saturated_needle_dark_shadow():
    t = Tissue(EyeParams.default(), G)
    tip = _insert(t, 0.5)
    r = OctRenderer(G, seed=5)
    img, lab = r.render(t, tip)
    ntop = r.needle_rows(tip)
    s = t.ground_truth().tip_slice
    cols = np.nonzero((ntop[s] != NO_NEEDLE) & (ntop[s] > 0))[0][:-15]
    band = np.stack([img[s, ntop[s, a]:ntop[s, a] + 9, a] for a in cols])
    assert np.mean(band == 255) > 0.9  # ~12 saturated rows (the last 3 fall off)
    under = np.stack([img[s, ntop[s, a] + 40:ntop[s, a] + 80, a] for a in cols[:len(cols) // 2]])
    ilm, rpe = _layers(t)
    a = int(round(t.ground_truth().tip_ascan)) + 120
    retina = img[s, int(ilm[s, a]) + 2:int(rpe[s, a]), a - 3:a + 3]
    assert under.mean() < 0.6 * retina.mean()
    # the RPE band brighter than the band above it, in the image
    rr = int(round(rpe[s, a]))
    rpe_band = img[s, rr:rr + 8, a - 20:a + 20].mean()
    ez_band = img[s, rr - 20:rr - 4, a - 20:a + 20].mean()
    assert rpe_band > ez_band


@pytest.mark.parametrize("kw", [{"needle_echo_rows": 5}, {"needle_echo_rows": 21}, {"needle_echo_rows": 12.5},
                                {"ez_db": 0.0}, {"ez_gap": 0.2}, {"tip_clear_um": -1.0}, {"rolloff_db": float("nan")},
                                {"rpe_db": 10.0}, {"band_jitter_db": 5.0}])
def test_bad_appearance_refused(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        Appearance(**kw)
    with pytest.raises(ValueError, match=name):
        OctRenderer(G, **kw)


def test_bad_shape_parameters_refused():
    with pytest.raises(ValueError, match="bounce_fraction"):
        EyeParams(bounce_fraction=0.8, residual_fraction=0.5)
    with pytest.raises(ValueError, match="tilt_x"):
        EyeParams(tilt_x=0.6)
    with pytest.raises(ValueError, match="thickness_m"):
        EyeParams(thickness_m=300 * G.spacing.axial_m)
    with pytest.raises(ValueError, match="label_layers"):
        OctRenderer(G, label_layers="left")
