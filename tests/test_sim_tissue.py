"""The simulated eye: shape calibration, needle-tissue interaction (dent, puncture, bounce-back), ground truth."""
import math

import numpy as np
import pytest

from retinject.drivers.sim.tissue import EyeParams, Tissue
from retinject.vocab.scan import ScanGeometry

G = ScanGeometry()
ROW = G.spacing.axial_m
U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])


def insertion(t: Tissue, speed=0.3e-3, dt=0.02, dur=5.0):
    out = []
    for k in range(int(dur / dt) + 1):
        ts = k * dt
        t.advance(ts, t.tip0_xyz_m + U45 * speed * ts)
        out.append(t.ground_truth())
    return out


def test_default_eye_matches_the_real_data_scale():
    t = Tissue(EyeParams.default(), G)
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    assert 160 < np.median(ilm) < 185
    assert 140 < np.median(rpe - ilm) < 156
    x, y, z = t.tip0_xyz_m
    i0, _ = t.rest_z(x, y)
    assert 200e-6 <= i0 - z <= 400e-6  # start above the ILM
    # the shaft (up-left at 45 deg) reaches the top edge inside the image
    assert x - z / math.tan(math.pi / 4) > 0


def test_sampled_eyes_cover_the_measured_ranges():
    rng = np.random.default_rng(1)
    th, tilt_rows, ilm_rows = [], [], []
    for _ in range(300):
        p = EyeParams.sample(rng)
        t = Tissue(p, G)
        ilm = np.empty((5, 1000))
        rpe = np.empty((5, 1000))
        t.layer_rows(ilm, rpe)
        th.append(np.median(rpe - ilm))
        tilt_rows.append(abs(ilm[2, -1] - ilm[2, 0]))
        ilm_rows.append(np.median(ilm))
        assert 40e-6 <= p.puncture_depth_m <= 150e-6
        assert p.rpe_coupling < 0.3
    q10, q25, q50, q75, q90 = np.percentile(th, [10, 25, 50, 75, 90])
    assert 142 <= q50 <= 154 and 133 <= q25 and q75 <= 164 and 125 <= q10 and q90 <= 180
    assert 160 <= np.median(ilm_rows) <= 185
    assert max(tilt_rows) > 250 and max(tilt_rows) < 420  # tilts up to ~250 rows and more across the scan
    # (tests/test_sim_shapes.py checks the rest of the real shapes)


def test_params_validated_with_the_field_named():
    with pytest.raises(ValueError, match="puncture_depth_m"):
        EyeParams(puncture_depth_m=1e-3)
    with pytest.raises(ValueError, match="thickness_m"):
        EyeParams(thickness_m=float("nan"))


def test_dent_puncture_and_bounce_back():
    p = EyeParams.default().replace(friction_drag=0.0)
    t = Tissue(p, G)
    gts = insertion(t)
    phases = [g.phase for g in gts]
    assert phases[0] == "outside" and "border" in phases and phases[-1] == "inside"
    k_p = next(i for i, g in enumerate(gts) if g.punctured)
    before = gts[k_p - 1]
    # before puncture: the ILM is pushed down with the tip (contact), the RPE moves much less
    assert before.indentation_m > 0.7 * p.puncture_depth_m
    assert before.ilm_z_m == pytest.approx(before.tip_xyz_m[2], abs=1e-9)
    ilm_push = before.ilm_z_m - before.ilm_rest_z_m
    _, rpe_rest = t.rest_z(before.tip_xyz_m[0], before.tip_xyz_m[1])
    rpe_push = before.rpe_z_m - float(rpe_rest)
    assert 0 < rpe_push < 0.3 * ilm_push
    assert before.thickness_m < gts[0].thickness_m - 0.5 * ilm_push  # compressed
    # puncture at the threshold
    assert gts[k_p].indentation_m == pytest.approx(p.puncture_depth_m)
    # bounce-back: the dent recoils with its time constant (ILM moves back up)
    k_tau = k_p + int(round(p.bounce_tau_s / 0.02))
    k_3tau = k_p + int(round(3 * p.bounce_tau_s / 0.02))
    a0 = gts[k_p].indentation_m
    fast = p.bounce_fraction * a0
    assert a0 - gts[k_tau].indentation_m == pytest.approx(fast * (1 - math.exp(-1)), rel=0.15)
    assert gts[k_3tau].indentation_m < a0 - 0.9 * fast
    assert gts[k_3tau].ilm_z_m < gts[k_p].ilm_z_m - 0.3 * p.puncture_depth_m
    # relaxation continues slowly, never below the residual
    assert gts[-1].indentation_m >= p.residual_fraction * a0 - 1e-12
    assert gts[-1].indentation_m < gts[k_3tau].indentation_m


def test_no_bounce_back_when_disabled():
    p = EyeParams.default().replace(bounce_fraction=0.0, relax_tau_s=6.0)
    gts = insertion(Tissue(p, G))
    k_p = next(i for i, g in enumerate(gts) if g.punctured)
    assert gts[k_p + 10].indentation_m > 0.9 * gts[k_p].indentation_m


def test_rel_depth_and_rows_consistent():
    t = Tissue(EyeParams.default(), G)
    gts = insertion(t, dur=4.0)
    for g in gts[::10]:
        assert g.rel_depth == pytest.approx((g.tip_xyz_m[2] - g.ilm_z_m) / (g.rpe_z_m - g.ilm_z_m))
        assert g.tip_row == pytest.approx(g.tip_xyz_m[2] / ROW)
        assert g.ilm_row == pytest.approx(g.ilm_z_m / ROW)
        d = g.as_dict()
        assert d["phase"] == g.phase and len(d["tip_xyz_m"]) == 3
    # layer_z at the tip agrees with layer_rows on the grid (same model)
    ilm = np.empty((5, 1000))
    rpe = np.empty((5, 1000))
    t.layer_rows(ilm, rpe)
    zi, zr = t.layer_z(G.x_of_ascan(np.arange(1000)), G.y_of_slice(1))
    np.testing.assert_allclose(zi / ROW, ilm[1], atol=1e-6)
    np.testing.assert_allclose(zr / ROW, rpe[1], atol=1e-6)


def test_eye_motion_moves_both_layers():
    p = EyeParams.default().replace(breathing_amp_m=50e-6, breathing_hz=0.25, heartbeat_amp_m=10e-6)
    t = Tissue(p, G)
    zs = []
    for k in range(40):
        t.advance(k * 0.1, t.tip0_xyz_m)
        zs.append(t.ground_truth().ilm_z_m)
    assert 80e-6 < max(zs) - min(zs) < 125e-6
    t0 = Tissue(EyeParams.default(), G)
    t0.advance(1.3, t0.tip0_xyz_m)
    assert t0.ground_truth().eye_motion_z_m == 0.0  # off by default


def test_bad_calls_rejected():
    t = Tissue(EyeParams.default(), G)
    t.advance(1.0, t.tip0_xyz_m)
    with pytest.raises(ValueError, match="backwards"):
        t.advance(0.5, t.tip0_xyz_m)
    with pytest.raises(ValueError, match="not finite"):
        t.advance(2.0, [np.nan, 0, 0])
    with pytest.raises(TypeError):
        Tissue({"a": 1}, G)


def test_friction_drags_the_ilm_rim_deeper_with_the_needle():
    base = EyeParams.default().replace(bounce_tau_s=0.1, relax_tau_s=0.8)
    g0 = insertion(Tissue(base.replace(friction_drag=0.0), G), dur=4.0)
    g1 = insertion(Tissue(base.replace(friction_drag=0.1), G), dur=4.0)
    k_p = next(i for i, g in enumerate(g0) if g.punctured)
    hole_z = g0[k_p].tip_xyz_m[2]
    for a, b in zip(g0[k_p + 5::20], g1[k_p + 5::20]):
        extra = min(0.1 * (a.tip_xyz_m[2] - hole_z), base.puncture_depth_m - base.residual_fraction * base.puncture_depth_m)
        assert b.indentation_m - a.indentation_m == pytest.approx(extra, rel=1e-6, abs=1e-12)
        assert b.ilm_z_m >= a.ilm_z_m  # the rim (and the hook at the needle) is deeper
