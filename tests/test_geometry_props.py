"""Property tests (hypothesis): the geometry chain never crashes, never leaves the volume, and reports
invalid results as invalid, over rotated/flipped scenes, random gaps, outlier needle points, empty classes
and random label noise. Plus one run of every kernel compiled with bounds checking (subprocess)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retinject.config import load_config
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, F_TIP_ABOVE_ILM, empty_estimate
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import synth_case
from retinject.vocab.scan import ScanGeometry

CFG = load_config()
G = ScanGeometry(5, 256, 240)
GEO = Geometry(G, CFG)
FIELDS_NEEDLE = ("tip_ascan", "tip_row", "tip_z_m")
FIELDS_LAYERS = ("ilm_row", "rpe_row", "ilm_z_m", "rpe_z_m", "thickness_m", "rel_depth", "target_z_m", "dist_m",
                 "ilm_conf_m", "rpe_conf_m")


def check_record(rec, geom, row_scale=1.0, col_scale=1.0):
    f = int(rec["flags"])
    ns, nr, na = geom.shape
    if f & F_NEEDLE_FOUND:
        assert 0 <= rec["tip_slice"] < ns
        for k in FIELDS_NEEDLE:
            assert np.isfinite(rec[k]), k
        assert -1.0 <= rec["tip_ascan"] <= na and -1.0 - row_scale <= rec["tip_row"] <= nr + row_scale
        assert rec["n_inliers"] >= CFG.geometry.min_needle_points
    else:
        assert rec["tip_slice"] == -1 and all(np.isnan(rec[k]) for k in FIELDS_NEEDLE)
        assert not f & (F_LAYERS_FOUND | F_TIP_ABOVE_ILM)
    if f & F_LAYERS_FOUND:
        assert f & F_NEEDLE_FOUND
        for k in FIELDS_LAYERS:
            assert np.isfinite(rec[k]), k
        assert rec["rpe_row"] > rec["ilm_row"] and rec["thickness_m"] > 0
        assert bool(f & F_TIP_ABOVE_ILM) == (rec["rel_depth"] < 0)
        assert 0.0 <= rec["confidence"] <= 1.0
    else:
        assert all(np.isnan(rec[k]) for k in FIELDS_LAYERS) and rec["confidence"] == 0.0
    assert 0 <= rec["n_inliers"] <= rec["n_needle_points"] <= ns * na


scene = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 10_000),
        "needle": st.booleans(),
        "depth_rows": st.floats(-60, 40),
        "flip": st.booleans(),
        "centre_slice_offset": st.floats(-3, 3),
        "radius_um": st.floats(30, 150),
        "angle_deg": st.floats(25, 65),
        "band": st.integers(1, 5),
        "ilm_visible_under_shaft": st.floats(0, 1),
        "dent_rows": st.floats(0, 30),
        "tip_ascan": st.floats(20, 230),
    }
)


# derandomize: CI runs the same 60 scenes every time (a new counterexample found while exploring goes into an
# explicit test below, as the one of 2026-12-16 did, instead of failing a random CI run)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(p=scene, gap_frac=st.floats(0, 0.9), n_out=st.integers(0, 300), drop=st.sampled_from([None, 1, 2, 3]),
       scale=st.sampled_from([1, 2, 4]), with_int=st.booleans(), data=st.data())
def test_chain_never_crashes_and_reports_validity(p, gap_frac, n_out, drop, scale, with_int, data):
    c = synth_case(G, noise=0.2, **p)
    lab = c.labels.copy()
    rng = np.random.default_rng(p["seed"])
    gaps = rng.random((G.n_slices, G.n_ascans)) < gap_frac  # random missing A-scans, all classes
    lab[:, :, :][np.broadcast_to(gaps[:, None, :], lab.shape)] = 0
    if drop is not None:
        lab[lab == drop] = 0
    idx = rng.integers(0, [G.n_slices, G.n_rows, G.n_ascans], (n_out, 3))
    lab[idx[:, 0], idx[:, 1], idx[:, 2]] = 1  # outlier needle points anywhere
    if scale > 1:
        lab = np.ascontiguousarray(lab[:, ::scale, ::scale])
    rec = empty_estimate()
    assert GEO.run(lab, rec, intensities=c.image if with_int else None, row_scale=scale, col_scale=scale,
                   target_p=data.draw(st.floats(0.05, 0.95)))
    check_record(rec, G, scale, scale)
    # a clean scene with enough needle is found, close to the truth
    if (p["needle"] and drop is None and gap_frac < 0.3 and n_out < 100 and c.tip_slice >= 0 and scale == 1
            and np.isfinite(c.needle_top).sum() > 60 and p["band"] >= 2):
        assert int(rec["flags"]) & F_NEEDLE_FOUND
        assert abs(rec["tip_row"] - c.tip_row) < 6 and abs(rec["tip_ascan"] - c.tip_ascan) < 6


def test_tip_on_the_ilm_near_the_left_edge_at_a_shallow_angle():
    """Found by the property test above (2026-12-16): a needle at 25 degrees whose tip sits on the ILM 20 A-scans
    from the left edge (dent 0, 2-row bands) was found 12 A-scans short; it holds since 2026-12-17 (the line's
    direction from each slice's own scatter; the synthetic off-axis slices ending at the axis's axial station)."""
    c = synth_case(G, noise=0.2, seed=0, needle=True, depth_rows=0.0, flip=False, centre_slice_offset=0.0,
                   radius_um=51.0, angle_deg=25.0, band=2, ilm_visible_under_shaft=1.0, dent_rows=0.0, tip_ascan=20.0)
    rec = empty_estimate()
    assert GEO.run(c.labels.copy(), rec, intensities=None, row_scale=1, col_scale=1, target_p=0.5)
    assert int(rec["flags"]) & F_NEEDLE_FOUND
    assert abs(rec["tip_row"] - c.tip_row) < 6 and abs(rec["tip_ascan"] - c.tip_ascan) < 6


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 0.2), rows=st.integers(2, 80), cols=st.integers(4, 240),
       scale=st.sampled_from([1, 3]))
def test_random_label_noise(seed, density, rows, cols, scale):
    rng = np.random.default_rng(seed)
    lab = np.where(rng.random((5, rows, cols)) < density, rng.integers(1, 4, (5, rows, cols)), 0).astype(np.uint8)
    rec = empty_estimate()
    ok = GEO.run(lab, rec, row_scale=scale, col_scale=scale)
    if rows * scale > G.n_rows + scale or cols * scale > G.n_ascans + scale:
        assert not ok
    else:
        assert ok
        check_record(rec, G, scale, scale)


BOUNDS_SCRIPT = r"""
import json, numpy as np
from retinject.config import load_config
from retinject.vocab.estimate import empty_estimate
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import synth_case
from retinject.vocab.scan import ScanGeometry
g = ScanGeometry(5, 128, 96)
geo = Geometry(g, load_config())
n = 0
for seed in range(6):
    c = synth_case(g, seed=seed, flip=seed % 2 == 1, radius_um=40, tip_ascan=[5, 90, 48, 2, 94, 60][seed],
                   depth_rows=[-20, 10, 100, 0, 30, -80][seed])
    lab = c.labels.copy()
    lab[:, :2] = 1 if seed == 3 else lab[:, :2]      # needle at the top edge
    lab[:, -1:, ::7] = 3                               # labels at the bottom edge
    for scale in (1, 2, 4):
        l2 = np.ascontiguousarray(lab[:, ::scale, ::scale])
        for img in (None, c.image, c.image.astype(np.float32) / 255):
            rec = empty_estimate()
            geo.run(l2, rec, intensities=img, row_scale=scale, col_scale=scale)
            n += 1
from retinject.rt.geometry.synth import ANNOTATION_KINDS, annotation_case, pool_labels
geo2 = Geometry(g, load_config(None, ["geometry.thin_end_um=60"]))
for i, kind in enumerate(ANNOTATION_KINDS):  # annotation shapes: extent from other slices, offset slices, hooks
    a = annotation_case(g, seed=i, kind=kind, truncate=True)
    for img in (None, c.image):
        rec = empty_estimate()
        geo2.run(a.labels, rec, intensities=img)
        n += 1
    rec = empty_estimate()
    geo2.run(pool_labels(a.labels, 4, 4), rec, intensities=c.image, row_scale=4, col_scale=4)
    n += 1
print(json.dumps({"runs": n}))
"""


@pytest.mark.slow
def test_kernels_with_bounds_checking(tmp_path):
    """Every kernel compiled with NUMBA_BOUNDSCHECK=1 (fresh cache): an out-of-bounds access raises IndexError."""
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "nbcache"))
    r = subprocess.run([sys.executable, "-c", BOUNDS_SCRIPT], env=env, capture_output=True, text=True, timeout=500,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["runs"] == 66
