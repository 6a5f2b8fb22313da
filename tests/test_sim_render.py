"""The OCT renderer: labels agree with the ground truth, shadow, needle visibility, determinism, cost, bad input."""
import math
import time

import numpy as np
import pytest

from retinject.drivers.sim.oct_render import NO_NEEDLE, Appearance, OctRenderer
from retinject.drivers.sim.tissue import EyeParams, Tissue
from retinject.vocab.scan import LABEL_ILM, LABEL_NEEDLE, LABEL_RPE, ScanError, ScanGeometry, validate_volume

G = ScanGeometry()
U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])


@pytest.fixture(scope="module")
def renderer():
    return OctRenderer(G, seed=3)


def state(travel_m, params=None):
    t = Tissue(params or EyeParams.default(), G)
    tip = t.tip0_xyz_m + U45 * travel_m
    t.advance(0.0, tip)
    return t, tip


def first_rows(lab, cls):
    """First row of class ``cls`` per (slice, A-scan), -1 where absent."""
    m = lab == cls
    has = m.any(axis=1)
    return np.where(has, m.argmax(axis=1), -1)


@pytest.mark.parametrize("travel_um", [150.0, 500.0, 900.0])  # outside, indenting, inside
def test_labels_match_ground_truth(renderer, travel_um):
    t, tip = state(travel_um * 1e-6)
    img, lab = renderer.render(t, tip)
    validate_volume(img, G)
    validate_volume(lab, G, labels=True)
    gt = t.ground_truth()
    s = gt.tip_slice
    # needle tip: the last needle-labelled A-scan of the tip's slice, and its first needle row
    cols = np.nonzero((lab[s] == LABEL_NEEDLE).any(axis=0))[0]
    assert abs(cols.max() - gt.tip_ascan) <= 1.0
    tip_row_lab = first_rows(lab, LABEL_NEEDLE)[s, cols.max()]
    assert abs(tip_row_lab - gt.tip_row) <= 1.5
    # the ILM and RPE first occurrences equal the tissue's rows wherever labelled
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    for cls, rows in ((LABEL_ILM, ilm), (LABEL_RPE, rpe)):
        fr = first_rows(lab, cls)
        seen = fr >= 0
        assert seen.mean() > 0.5
        assert np.abs(fr[seen] - rows[seen]).max() <= 0.5 + 1e-9
    # ground truth layers under the tip agree with the label rows next to the tip (within the dent slope)
    a = int(round(gt.tip_ascan))
    right = first_rows(lab, LABEL_ILM)[s, a + 1:a + 4]
    right = right[right >= 0]
    assert right.size and abs(right[0] - gt.ilm_row) <= 3.0 + 1.21 * 3
    rr = first_rows(lab, LABEL_RPE)[s, a + 1:a + 6]
    rr = rr[rr >= 0]
    assert rr.size and abs(rr[0] - gt.rpe_row) <= 2.0


def test_shadow_hides_layers_under_the_shaft(renderer):
    t, tip = state(500e-6)
    img, lab = renderer.render(t, tip)
    ntop = renderer.needle_rows(tip)
    s = t.ground_truth().tip_slice
    in_img = (ntop[s] != NO_NEEDLE) & (ntop[s] >= 0)
    cols = np.nonzero(in_img)[0]
    assert cols.size > 100
    # the shaft proper (behind the needle's thin end, ``tip_clear_um`` = 40 um = 10 A-scans) hides the layers
    clear = int(math.ceil(renderer.appearance.tip_clear_um * 1e-6 / G.spacing.lateral_m))
    for a in cols[:-clear - 1]:
        below = lab[s, ntop[s, a]:, a]
        assert not np.isin(below, (LABEL_ILM, LABEL_RPE)).any()
    # the A-scans under the needle's end cross only its thin tip: the RPE is seen (and labelled) there
    end = cols[-3:]
    assert all((lab[s, ntop[s, a]:, a] == LABEL_RPE).any() for a in end)
    # the image is dark (noise only) under the shaft where the retina would be, bright beside it
    a = cols[len(cols) // 2]
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    r0, r1 = int(ilm[s, a]) + 2, int(ilm[s, a]) + 20
    b = cols.max() + 40
    rb0, rb1 = int(ilm[s, b]) + 2, int(ilm[s, b]) + 20
    assert img[s, r0:r1, a - 3:a + 3].mean() < 0.5 * img[s, rb0:rb1, b - 3:b + 3].mean()


def test_needle_absent_in_outer_slices_for_an_offset():
    t, tip = state(500e-6)
    seen = []
    for y_um in (0.0, 20.0, -20.0, 35.0):
        r = OctRenderer(G, seed=0, needle_radius_m=55e-6)
        tp = tip.copy()
        tp[1] = y_um * 1e-6
        _, lab = r.render(t, tp)
        seen.append([bool((lab[s] == LABEL_NEEDLE).any()) for s in range(5)])
    assert seen[0] == [True] * 5  # centred: |dy| <= 50 um < radius everywhere
    assert seen[1] == [False, True, True, True, True]  # +20 um: slice 0 at -50 um is 70 um away
    assert seen[2] == [True, True, True, True, False]
    assert seen[3][0] is False and seen[3][1] is False and seen[3][4] is True
    # slices that do not see the needle have no shadow: layers labelled across the whole width
    r = OctRenderer(G, seed=0)
    tp = tip.copy()
    tp[1] = 20e-6
    _, lab = r.render(t, tp)
    assert (first_rows(lab, LABEL_ILM)[0] >= 0).mean() > 0.99


def test_determinism_per_seed():
    t, tip = state(500e-6)
    a1, l1 = OctRenderer(G, seed=11).render(t, tip)
    a2, l2 = OctRenderer(G, seed=11).render(t, tip)
    a3, _ = OctRenderer(G, seed=12).render(t, tip)
    assert np.array_equal(a1, a2) and np.array_equal(l1, l2)
    assert not np.array_equal(a1, a3)
    r = OctRenderer(G, seed=5, randomize=True)
    b1, _ = r.render(t, tip, frame_seed=99)
    ap1 = r.last_appearance
    b2, _ = r.render(t, tip, frame_seed=99)
    assert np.array_equal(b1, b2) and r.last_appearance == ap1


def test_image_content_layers_and_speckle(renderer):
    t, tip = state(150e-6)
    img, lab = renderer.render(t, tip)
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    a = np.arange(700, 900)
    s = 0
    def band(r0, r1):  # mean intensity at relative depths [r0, r1)
        vals = []
        for c in a:
            i0, th = ilm[s, c], rpe[s, c] - ilm[s, c]
            vals.append(img[s, int(i0 + r0 * th):int(i0 + r1 * th) + 1, c].mean())
        return np.mean(vals)
    nfl, onl, rpe_b = band(0.0, 0.1), band(0.52, 0.68), band(1.0, 1.06)
    vitreous = img[s, 20:80, a].mean()
    assert nfl > onl + 30 and rpe_b > onl + 30 and onl > vitreous
    # speckle: strong pixel-to-pixel fluctuation inside a homogeneous band
    patch = np.array([img[s, int(ilm[s, c] + 0.55 * (rpe[s, c] - ilm[s, c])), c] for c in a], float)
    assert patch.std() > 8


def test_randomised_appearance_varies():
    t, tip = state(500e-6)
    r = OctRenderer(G, seed=1, randomize=True)
    means = []
    for k in range(4):
        img, lab = r.render(t, tip)
        means.append(img.mean())
        assert lab is not None
    assert np.ptp(means) > 2
    a = Appearance.sample(np.random.default_rng(0))
    assert Appearance.RANGES["snr_db"][0] <= a.snr_db <= Appearance.RANGES["snr_db"][1]


def test_bad_input_rejected(renderer):
    t, tip = state(500e-6)
    with pytest.raises(ScanError, match="needle tip"):
        renderer.render(t, [1.0, 2.0])
    with pytest.raises(ScanError, match="img_out"):
        renderer.render(t, tip, img_out=np.zeros((5, 10, 10), np.uint8))
    with pytest.raises(ScanError, match="layer rows"):
        renderer.render_layers(np.zeros((5, 1000)), np.zeros((5, 1000)), tip)
    with pytest.raises(ScanError, match="not finite"):
        renderer.render(t, [np.nan, 0, 0])
    with pytest.raises(ValueError, match="needle_radius_m"):
        OctRenderer(G, needle_radius_m=1.0)
    with pytest.raises(ValueError, match="Appearance.gamma"):
        OctRenderer(G, gamma=9.0)


def test_render_cost_generous_bound(renderer):
    t, tip = state(500e-6)
    img = np.empty(G.shape, np.uint8)
    lab = np.empty(G.shape, np.uint8)
    renderer.render(t, tip, img, lab)
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        renderer.render(t, tip, img, lab)
        ts.append(time.perf_counter() - t0)
    assert np.median(ts) < 0.2  # the real figure comes from benchmarks/bench_render.py (<= 15 ms goal)


def test_weak_shadow_shows_and_labels_the_layers_under_the_needle():
    t, tip = state(500e-6)
    r = OctRenderer(G, seed=2, shadow_db=25.0, snr_db=40.0)
    img, lab = r.render(t, tip)
    ntop = r.needle_rows(tip)
    s = t.ground_truth().tip_slice
    cols = np.nonzero((ntop[s] != NO_NEEDLE) & (ntop[s] >= 0))[0]
    fr = first_rows(lab, LABEL_RPE)[s, cols]
    assert (fr >= 0).mean() > 0.9  # visible through a weak shadow -> labelled
    strong = OctRenderer(G, seed=2, tip_clear_um=0.0)  # 40 dB shadow up to the very tip hides everything
    _, lab2 = strong.render(t, tip)
    assert (first_rows(lab2, LABEL_RPE)[s, cols] >= 0).mean() == 0.0


def test_speckle_textures_are_heavy_tailed():
    from retinject.drivers.sim.oct_render import texture

    for i in range(3):
        inten = 10 ** (texture(i).astype(float) / 40.0)  # 0.25 dB units -> linear intensity
        inten /= inten.mean()
        # exponential (fully developed speckle) would give exp(-5) = 0.0067; K-distributed is heavier
        assert (inten > 5).mean() > 0.008
