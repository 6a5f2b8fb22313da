"""SimWorld: acquisition timing, determinism, an insertion's phases in the ground truth, configuration."""
import math

import numpy as np
import pytest

from retinject.drivers.sim.world import SimWorld
from retinject.config import ConfigError, load_config
from retinject.vocab.scan import LABEL_NEEDLE

U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])


def mover(world, speed):
    tip0 = world.tip0_xyz_m
    return lambda t_ns: tip0 + U45 * speed * t_ns * 1e-9


def test_timing_mid_acquisition_and_per_slice_sampling():
    w = SimWorld(load_config())
    assert w.frame_period_ns == 115_000_000
    calls = []
    f0 = mover(w, 1e-3)

    def tip_of_t(t):
        calls.append(t)
        return f0(t)

    fr = w.acquire(1_000_000_000, tip_of_t)
    assert fr.t_acq_ns == 1_000_000_000 + 57_500_000
    assert fr.frame_seq == 0 and w.acquire(2_000_000_000, tip_of_t).frame_seq == 1
    times = w.slice_times_ns(1_000_000_000)
    assert np.all(np.diff(times) == 23_000_000) and times[2] == 1_057_500_000
    # each slice saw the tip at its own time: tips differ slice to slice while the needle moves
    d = np.diff(fr.tips_xyz_m[:, 0])
    assert np.allclose(d, 1e-3 * 23e-3 * math.cos(math.pi / 4), rtol=1e-6)
    assert fr.truth.tip_xyz_m[0] == pytest.approx(f0(fr.t_acq_ns)[0])
    with pytest.raises(ValueError, match="before the previous"):
        w.acquire(0, tip_of_t)


def test_same_seed_same_frames_other_seed_differs():
    cfg = load_config(overrides=["sim.randomize_eye=true"])
    a, b, c = SimWorld(cfg, seed=7), SimWorld(cfg, seed=7), SimWorld(cfg, seed=8)
    assert a.params == b.params and a.params != c.params
    fa = a.acquire(0, mover(a, 0.3e-3))
    fb = b.acquire(0, mover(b, 0.3e-3))
    fc = c.acquire(0, mover(c, 0.3e-3))
    assert np.array_equal(fa.image, fb.image) and np.array_equal(fa.labels, fb.labels)
    assert fa.truth == fb.truth
    assert not np.array_equal(fa.image, fc.image)


def test_insertion_shows_dent_puncture_and_bounce_back():
    w = SimWorld(load_config())
    f = mover(w, 0.3e-3)
    gts = []
    for k in range(45):
        fr = w.acquire(k * w.frame_period_ns, f, labels=False)
        assert fr.labels is None
        gts.append(fr.truth)
    phases = [g.phase for g in gts]
    assert phases[0] == "outside" and "border" in phases and phases[-1] == "inside"
    k_p = next(i for i, g in enumerate(gts) if g.punctured)
    # before puncture the ILM under the tip goes down with the tip
    pre = [g for g in gts[:k_p] if g.indentation_m > 0]
    assert len(pre) >= 2 and pre[-1].ilm_z_m > pre[0].ilm_z_m
    assert pre[-1].ilm_z_m - pre[-1].ilm_rest_z_m > 40e-6
    # after it the ILM springs back up while the tip keeps going down
    assert gts[k_p + 4].ilm_z_m < gts[k_p - 1].ilm_z_m - 30e-6
    assert gts[k_p + 4].tip_xyz_m[2] > gts[k_p - 1].tip_xyz_m[2]
    assert gts[-1].rel_depth > 0.3


def test_needle_labels_track_the_moving_tip():
    w = SimWorld(load_config())
    f = mover(w, 0.3e-3)
    last = []
    for k in range(3):
        fr = w.acquire(k * w.frame_period_ns, f)
        s = fr.truth.tip_slice
        cols = np.nonzero((fr.labels[s] == LABEL_NEEDLE).any(axis=0))[0]
        last.append(cols.max())
        # the middle slice is acquired at mid-acquisition: its needle ends where the ground truth says
    assert last[0] < last[1] < last[2]


@pytest.mark.parametrize("override, needle", [
    ("sim.frame_period_ms=1", "sim.frame_period_ms"),
    ("sim.needle_diameter_um=5", "sim.needle_diameter_um"),
    ("sim.breathing_amp_um=-3", "sim.breathing_amp_um"),
    ("sim.label_band_rows=0", "sim.label_band_rows"),
    ("sim.label_layers=left", "sim.label_layers"),
    ("sim.randomize_appearance=3", "true or false"),
    ("sim.bogus=1", "unknown key sim.bogus"),
])
def test_bad_sim_config_rejected(override, needle):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=[override])
    assert needle in str(e.value)


def test_config_reaches_the_world():
    cfg = load_config(overrides=["sim.frame_period_ms=50", "sim.breathing_amp_um=40", "sim.bounce_back=false",
                                 "sim.needle_diameter_um=200", "scan.n_ascans=500", "scan.lateral_um=8",
                                 "sim.label_layers=from_entry"])
    w = SimWorld(cfg)
    assert w.renderer.label_layers == "from_entry"
    assert w.frame_period_ns == 50_000_000
    assert w.params.breathing_amp_m == pytest.approx(40e-6) and w.params.bounce_fraction == 0.0
    assert w.renderer.needle_radius_m == pytest.approx(100e-6)
    fr = w.acquire(0, lambda t: w.tip0_xyz_m)
    assert fr.image.shape == (5, 1024, 500)


def test_random_scene_for_training_is_deterministic_and_varied():
    from retinject.drivers.sim.oct_render import OctRenderer
    from retinject.drivers.sim.world import random_scene
    from retinject.vocab.scan import ScanGeometry, validate_volume

    g = ScanGeometry()
    out = []
    for _ in range(2):
        r = OctRenderer(g, seed=0, randomize=True)
        rng = np.random.default_rng(5)
        out.append([random_scene(g, rng, r) for _ in range(16)])
    phases = set()
    for (i1, l1, g1), (i2, l2, g2) in zip(*out):
        assert np.array_equal(i1, i2) and np.array_equal(l1, l2) and g1 == g2
        validate_volume(l1, g, labels=True)
        phases.add(g1.phase)
        cols = np.nonzero((l1[g1.tip_slice] == LABEL_NEEDLE).any(axis=0))[0]
        assert abs(cols.max() - g1.tip_ascan) <= 1.0
    assert phases == {"outside", "border", "inside"}


def test_travel_to_rel_depth():
    w = SimWorld(load_config())
    t = w.tissue
    for rel in (0.0, 0.5, 0.9):
        s = t.travel_to_rel_depth(rel)
        p = t.tip0_xyz_m + U45 * s
        i, r = t.rest_z(p[0], p[1])
        assert (p[2] - i) / (r - i) == pytest.approx(rel, abs=1e-3)


def test_bad_tip_function_rejected_clearly():
    w = SimWorld(load_config())
    with pytest.raises(ValueError, match="3 finite coordinates"):
        w.acquire(0, lambda t: [0.0, 0.0])
    with pytest.raises(ValueError, match="3 finite coordinates"):
        w.acquire(0, lambda t: [0.0, np.inf, 0.0])


def test_last_layer_rows_are_what_was_rendered():
    w = SimWorld(load_config())
    fr = w.acquire(0, mover(w, 1e-3))
    ilm, rpe = w.last_layer_rows
    lab = fr.labels
    for s in range(5):
        m = lab[s] == 3
        cols = np.nonzero(m.any(axis=0))[0]
        assert np.abs(m[:, cols].argmax(axis=0) - rpe[s, cols]).max() <= 0.5 + 1e-9
