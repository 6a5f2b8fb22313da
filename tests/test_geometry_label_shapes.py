"""The geometry on label volumes with the shapes of real annotations (issue 15): polylines rasterised 3 rows
thick as the Supervisely loader does, classes 1 needle / 2 ILM / 3 RPE, (5, 1024, 1000), the needle entering
from the top edge down and to the right at 45 deg. Drawn by hand here (the failure shapes), plus a property
test over random deep-needle shapes from ``retinject.rt.geometry.synth.annotation_case`` and the evaluation command."""
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from retinject.config import load_config
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, F_RPE_INPAINTED, F_TIP_EXTENDED, empty_estimate
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import annotation_case, draw_polyline
from retinject.vocab.scan import ScanGeometry

CFG = load_config()
GEOM = ScanGeometry()
SLOPE = GEOM.spacing.lateral_m / GEOM.spacing.axial_m  # rows per A-scan of a 45 deg needle
TOL = 4.0  # rows


@pytest.fixture(scope="module")
def geo():
    return Geometry(GEOM, CFG)


def _run(geo, lab):
    rec = empty_estimate()
    assert geo.run(lab, rec)
    return rec


def _ilm(x):
    """The undeformed ILM (rows): tilted, slightly curved."""
    return 200.0 + 0.12 * (x - 500.0) + 2e-5 * (x - 500.0) ** 2


def _rpe(x):
    return _ilm(x) + 150.0


def _hooked_ilm(xc, rc, x1=999.0):
    """ILM polyline from the needle at the crossing (xc, rc), bending up steeply onto the undeformed ILM."""
    xs = [xc, xc + 3, xc + 8, xc + 16, xc + 28]
    ys = [rc, rc - 0.45 * (rc - _ilm(xc + 3)), _ilm(xc + 8) + 0.25 * (rc - _ilm(xc)), _ilm(xc + 16) + 4.0, _ilm(xc + 28)]
    xs += list(np.arange(xc + 40, x1, 40.0)) + [x1]
    ys += [_ilm(x) for x in xs[5:]]
    return np.array(xs, float), np.array(ys, float)


def _deep_volume(tip_a=600.0, rel=0.9, run_past=45.0, slice_ends=None, slice_drop=None, rpe_from=None,
                 rpe_to=999.0, ilm_last=False, thin_end=12.0):
    """A deep needle (relative depth ``rel`` at its tip) that crossed the ILM ``run_past`` A-scans before its tip;
    the ILM hooked onto the shaft at the crossing and not labelled left of it; the RPE labelled outside the shadow
    and under the needle's last ``thin_end`` A-scans, from ``rpe_from`` (default: left edge) to ``rpe_to``.
    ``slice_ends``: {slice: A-scan where that slice's needle label stops}; ``slice_drop``: {slice: rows lower}
    (slices not in it have no needle; a lower slice ends at the same axial station as the top one).
    Returns (labels, truth dict)."""
    slice_drop = {1: 3.0, 2: 0.0, 3: 3.0} if slice_drop is None else slice_drop
    slice_ends = slice_ends or {}
    rpe_t = _rpe(tip_a)
    ilm_t = _ilm(tip_a)
    for _ in range(20):  # the ILM at the tip is the hook's where the needle has not run far past the crossing
        tip_r = ilm_t + rel * (rpe_t - ilm_t)
        xc = tip_a - run_past
        rc = tip_r - SLOPE * run_past
        ilm_t = float(np.interp(tip_a, *_hooked_ilm(xc, rc)))
    x0 = tip_a - tip_r / SLOPE  # the needle enters at the top edge
    lab = np.zeros(GEOM.shape, np.uint8)
    for s in range(5):
        drop = slice_drop.get(s)
        # RPE: left of the shadow, under the thin end and beyond the tip (split in two by the shadow)
        lo = 0.0 if rpe_from is None else rpe_from
        for a0, a1 in ((lo, x0 - 1), (max(lo, tip_a - thin_end), rpe_to)):
            if a1 - a0 > 2:
                xs = np.arange(a0, a1, 10.0)
                draw_polyline(lab, s, np.r_[xs, a1], _rpe(np.r_[xs, a1]), 3, keep=[1])
        hx, hy = _hooked_ilm(xc, rc + (drop or 0.0))
        if not ilm_last:
            draw_polyline(lab, s, hx, hy, 2, keep=[1])
        if drop is not None:
            # a slice lower by `drop` sees the cylinder's generator that ends at the same axial station as the top one
            # (a blunt cannula's flat end): back by drop/2 in metres at 45 deg
            end = min(slice_ends.get(s, tip_a), tip_a - 0.5 * drop / SLOPE)
            draw_polyline(lab, s, np.array([x0, end]), np.array([0.0, SLOPE * (end - x0)]) + drop, 1)
        if ilm_last:  # the later line wins where they overlap
            draw_polyline(lab, s, hx, hy, 2)
    truth = {"tip_a": tip_a, "tip_r": tip_r, "ilm": ilm_t, "rpe": rpe_t, "rel": rel, "xc": xc,
             "ilm_line": _hooked_ilm(xc, rc)}
    return lab, truth


def _check(rec, truth, tol=TOL):
    f = int(rec["flags"])
    assert f & F_NEEDLE_FOUND and f & F_LAYERS_FOUND, f
    assert abs(rec["tip_row"] - truth["tip_r"]) <= tol, (rec["tip_row"], truth["tip_r"])
    assert abs(rec["tip_ascan"] - truth["tip_a"]) <= tol, (rec["tip_ascan"], truth["tip_a"])
    a = float(rec["tip_ascan"])
    ilm_a = float(np.interp(a, *truth["ilm_line"]))
    assert abs(rec["ilm_row"] - ilm_a) <= tol, (rec["ilm_row"], ilm_a)
    assert abs(rec["rpe_row"] - _rpe(a)) <= tol, (rec["rpe_row"], _rpe(a))
    assert abs(rec["rel_depth"] - truth["rel"]) <= 0.04


@pytest.mark.parametrize("run_past", [30.0, 45.0, 55.0])
def test_deep_needle_not_cut_short_at_the_ilm_hook(geo, run_past):
    """The highest (centre) slice's needle label stops at the ILM crossing (the annotator did not follow it into
    the tissue there); the slices beside it run on to the tip: the tip is where the needle evidence ends, not
    at the crossing (50-60 rows short, relative depth ~0.4 instead of 0.9)."""
    lab, truth = _deep_volume(run_past=run_past, slice_ends={2: 600.0 - run_past + 2})
    rec = _run(geo, lab)
    _check(rec, truth)
    assert rec["tip_slice"] == 2  # the height is still the centre slice's
    assert int(rec["flags"]) & F_TIP_EXTENDED
    assert 0.0 < rec["tip_conf"] < 1.0 and rec["confidence"] > CFG.safety.min_confidence


def test_deep_needle_seen_to_its_end_only_off_the_axis(geo):
    """Only an outer slice, off the needle's axis (its top 8 or 16 rows lower: beyond the line fit's inlier band),
    shows the needle to its end; the others stop at the crossing."""
    for drop in (8.0, 16.0):
        lab, truth = _deep_volume(rel=0.85, slice_drop={1: 0.0, 2: 1.0, 3: drop}, slice_ends={1: 557.0, 2: 557.0})
        _check(rec := _run(geo, lab), truth)
        assert rec["tip_slice"] == 1


@pytest.mark.parametrize("ilm_last", [False, True])
def test_deep_needle_with_the_ilm_hook_drawn_over_it(geo, ilm_last):
    """Every slice runs to the tip; the ILM hook meets the shaft (drawn over the needle where they cross, or
    not): the crossing does not end the needle."""
    lab, truth = _deep_volume(rel=0.95, run_past=50.0, ilm_last=ilm_last)
    rec = _run(geo, lab)
    _check(rec, truth)
    assert not int(rec["flags"]) & F_TIP_EXTENDED


def test_rpe_labelled_below_the_needle_end_is_used(geo):
    """The RPE is labelled under the needle's thin end and a few A-scans beyond the tip only (nothing further
    right, nothing left of the crossing): the label at the tip A-scan is the evidence, not a fill."""
    lab, truth = _deep_volume(rel=0.8, rpe_from=420.0, rpe_to=612.0)
    rec = _run(geo, lab)
    _check(rec, truth)
    assert not int(rec["flags"]) & F_RPE_INPAINTED and rec["rpe_conf"] > 0.99


def test_rpe_pressed_down_below_the_tip(geo):
    """A needle near the RPE presses it down under its end (14 rows); the RPE labelled there is used."""
    lab, truth = _deep_volume(rel=0.97, thin_end=15.0)
    tip_a = truth["tip_a"]
    for s in range(5):
        lab[s][lab[s] == 3] = 0
        xs = np.arange(0.0, 1000.0, 2.0)
        press = 14.0 * np.exp(-0.5 * ((xs - tip_a) / 12.0) ** 2)
        vis = (xs < tip_a - 505) | (xs > tip_a - 15)  # outside the shadow and under the thin end
        for run in np.split(np.flatnonzero(vis), np.flatnonzero(np.diff(np.flatnonzero(vis)) > 1) + 1):
            if len(run) > 1:
                draw_polyline(lab, s, xs[run], _rpe(xs[run]) + press[run], 3, keep=[1])
    rec = _run(geo, lab)
    assert abs(rec["tip_row"] - truth["tip_r"]) <= TOL
    assert abs(rec["rpe_row"] - (_rpe(rec["tip_ascan"]) + 14.0)) <= TOL, rec["rpe_row"] - _rpe(rec["tip_ascan"])


def test_shallow_needle_split_layers_and_missing_outer_slices(geo):
    """A needle just inside the retina (relative depth 0.3) seen in slices 1-3 only; ILM and RPE split in two
    by the shadow, labelled over part of the width."""
    lab, truth = _deep_volume(rel=0.3, run_past=12.0, rpe_from=80.0, rpe_to=900.0)
    _check(_run(geo, lab), truth)


def test_labels_alone_through_analyze(tmp_path, capsys):
    """The same path as ``retinject analyze FILE --labels --json``."""
    from retinject.cli import main

    lab, truth = _deep_volume(slice_ends={2: 560.0})
    f = tmp_path / "deep.npy"
    np.save(f, lab)
    rc = main(["analyze", str(f), "--labels", "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    d = json.loads(out.strip().splitlines()[-1])
    assert abs(d["tip"]["row"] - truth["tip_r"]) <= TOL and abs(d["relative_depth"] - truth["rel"]) <= 0.04
    assert d["tip_extended"] and set(d["confidences"]) == {"tip", "ilm", "rpe"}


deep_shape = st.fixed_dictionaries({
    "seed": st.integers(0, 100_000),
    "rel_depth": st.floats(0.75, 1.0),
    "run_past_crossing": st.floats(30.0, 55.0),
    "truncate": st.booleans(),
    "priority": st.booleans(),
    "kind": st.sampled_from(["deep", "split", "partial"]),
})


def _corner(seed, kind="split", truncate=False):
    return {"seed": seed, "rel_depth": 1.0, "run_past_crossing": 30.0, "truncate": truncate, "priority": False,
            "kind": kind}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=deep_shape)
# found by CI (2026-12-17): the RPE pressed down 18 rows under the tip, and the ILM's hook beside it, dropped as
# outliers from a fit that cannot follow them (4.5-5.7 rows off)
@example(p=_corner(100000, truncate=True))
@example(p=_corner(160))
# the tip extended only by a slice far off the axis (4.2-5.7 rows short before the extent was taken along the axis)
@example(p=_corner(279, truncate=True))
@example(p=_corner(3, "deep", truncate=True))
def test_random_deep_needle_shapes(geo, p):
    p = dict(p)
    kind = p.pop("kind")
    c = annotation_case(GEOM, kind=kind, **p)
    rec = _run(geo, c.labels)
    f = int(rec["flags"])
    assert f & F_NEEDLE_FOUND and f & F_LAYERS_FOUND
    assert abs(rec["tip_row"] - c.tip_row) <= TOL, (rec["tip_row"], c.tip_row, c.params)
    s = int(rec["tip_slice"])
    ax = np.arange(GEOM.n_ascans, dtype=float)
    a = float(rec["tip_ascan"])
    assert abs(rec["ilm_row"] - np.interp(a, ax, c.ilm[s])) <= TOL, c.params
    assert abs(rec["rpe_row"] - np.interp(a, ax, c.rpe[s])) <= TOL, c.params
    assert abs(rec["rel_depth"] - c.rel_depth) <= 0.04
    assert rec["tip_conf"] > CFG.safety.min_tip_confidence


def test_annotation_case_shapes():
    """The generator makes what it says: the needle from the top edge, absent from slice 0 or 4, the ILM not
    labelled left of the crossing (unless asked), the tip at the requested relative depth."""
    c = annotation_case(GEOM, 3, "deep", rel_depth=0.9, run_past_crossing=40.0, truncate=False)
    assert abs(c.rel_depth - 0.9) < 0.03
    seen = [s for s in range(5) if (c.labels[s] == 1).any()]
    assert 0 not in seen or 4 not in seen
    assert min(np.flatnonzero((c.labels[c.tip_slice] == 1).any(axis=0))) < c.tip_ascan - 100
    assert (c.labels[c.tip_slice, :3] == 1).any()  # from the top edge
    ilm_cols = np.flatnonzero((c.labels[c.tip_slice] == 2).any(axis=0))
    if c.params["label_from"] >= c.crossing_ascan:
        assert ilm_cols.min() >= c.crossing_ascan - 2
    assert abs(c.tip_ascan - c.crossing_ascan - 40.0) < 3.0
    with pytest.raises(ValueError):
        annotation_case(GEOM, 0, "sideways")


def test_label_shapes_evaluation_meets_the_targets():
    from retinject.tools.eval.label_shapes import evaluate

    res = evaluate(n=16, seed=1000)
    assert res["n"] == 16 and res["targets_met"], res["all"]
