"""retinject.rt.perception: one frame -> one estimate, never raising on bad input; temporal plausibility of the RPE."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from retinject.config import load_config
from retinject.vocab.clock import MonotonicClock
from retinject.vocab.estimate import F_BAD_INPUT, F_IMPLAUSIBLE, F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate, estimate_valid

MODEL = Path(__file__).resolve().parents[1] / "models" / "onnx" / "segmenter.onnx"
pytestmark = pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")


@pytest.fixture(scope="module")
def perc():
    from retinject.rt.perception import Perception

    p = Perception(load_config())
    p.warmup()
    return p


@pytest.fixture(scope="module")
def frame():
    from retinject.drivers.sim.world import SimWorld

    w = SimWorld(load_config())
    tip0 = w.tip0_xyz_m
    return w.acquire(0, lambda t: tip0, labels=False)


def test_simulated_frame_gives_a_valid_estimate_near_truth(perc, frame):
    rec = empty_estimate()
    perc.reset()
    assert perc.process(frame.image, frame.t_acq_ns, 7, rec, MonotonicClock())
    assert estimate_valid(rec)
    g = frame.truth
    assert int(rec["frame_seq"]) == 7 and int(rec["t_acq_ns"]) == frame.t_acq_ns
    assert abs(float(rec["tip_row"]) - g.tip_row) < 6.0  # rows (3.3 um): generous; accuracy is the geometry's test
    assert abs(float(rec["ilm_row"]) - g.ilm_row) < 6.0
    assert abs(float(rec["rpe_row"]) - g.rpe_row) < 6.0
    assert rec["t_seg_done_ns"] >= rec["t_frame_done_ns"] and rec["t_geom_done_ns"] >= rec["t_seg_done_ns"]


@pytest.mark.parametrize(
    "make, why",
    [
        (lambda f: f[:, :512], "shape"),
        (lambda f: f.astype(np.int16), "dtype"),
        (lambda f: np.full(f.shape, np.nan, np.float32), "NaN"),
        (lambda f: np.zeros_like(f), "blank"),
        (lambda f: np.full_like(f, 255), "saturated"),
        (lambda f: np.concatenate([f[:2], np.zeros_like(f[:1]), f[3:]]), "slice 2"),
        (lambda f: [[1, 2, 3]], "numpy array"),
        # issue 16: a valid float64 volume in [0, 1] used to raise ScanError out of the segmenter
        (lambda f: f.astype(np.float64) / 255.0, "dtype float64"),
        (lambda f: f.astype(np.float32), "[0, 1]"),  # float intensities on the 0..255 scale
    ],
)
def test_bad_frames_are_flagged_never_raised(perc, frame, make, why):
    rec = empty_estimate()
    ok = perc.process(make(frame.image), 1, 3, rec, MonotonicClock())
    assert not ok
    assert int(rec["flags"]) == F_BAD_INPUT
    assert why in perc.last_error
    assert int(rec["frame_seq"]) == 3 and np.isnan(float(rec["tip_row"]))


def test_a_segmenter_refusal_is_flagged_never_raised(frame):
    """Whatever the segmenter refuses with ScanError (a check perception's own does not make) becomes a flagged
    estimate, with the segmenter's reason; the motion model coasts."""
    from retinject.vocab.scan import ScanError
    from retinject.rt.perception import Perception

    class Refusing:
        row_scale = col_scale = 4.0

        def segment(self, vol):
            raise ScanError("segmenter: something about this volume")

    p = Perception(load_config(), segmenter=Refusing())
    rec = empty_estimate()
    assert p.process(frame.image, 1, 4, rec, MonotonicClock()) is False
    assert int(rec["flags"]) == F_BAD_INPUT and "something about this volume" in p.last_error
    assert int(rec["frame_seq"]) == 4 and np.isnan(float(rec["tip_row"]))


def test_float32_frame_in_unit_range_is_processed(perc, frame):
    rec = empty_estimate()
    perc.reset()
    assert perc.process(frame.image.astype(np.float32) / 255.0, frame.t_acq_ns, 8, rec, MonotonicClock())
    assert estimate_valid(rec) and not int(rec["flags"]) & F_BAD_INPUT


def test_rpe_jump_between_frames_is_implausible(perc):
    perc.reset()
    rec = empty_estimate()
    rec["ilm_median_z_m"] = 180 * 3.3e-6
    seen = []
    for rpe_row in (321, 320, 220, 321, 220, 220, 220, 220):
        rec["flags"] = F_LAYERS_FOUND | F_NEEDLE_FOUND
        rec["rpe_z_m"] = rpe_row * 3.3e-6
        perc._plausibility(rec)
        seen.append(bool(int(rec["flags"]) & F_IMPLAUSIBLE))
        if seen[-1]:
            assert not int(rec["flags"]) & F_LAYERS_FOUND
    # one outlier rejected, the good value accepted again; a persistent change re-seeds after three frames
    assert seen == [False, False, True, False, True, True, True, False]
    perc.reset()


def test_rpe_plausibility_takes_the_eye_position_from_the_motion_model(perc):
    """The median ILM of a tilted retina moves with the columns the segmentation labels (26 rows between two frames
    of one still eye with ``sim.randomize_appearance``): with a motion model the eye's position is the model's, so a
    still RPE under a jumping median is plausible, and an RPE that jumps while the eye stays is not; a whole-eye
    motion (model and RPE together) is plausible."""
    from retinject.vocab.estimate import MO_VALID

    um = 1e-6
    perc.reset()
    rec = empty_estimate()
    seen = []
    # (median ILM um, RPE um, eye position in the model um)
    for med, rpe, eye in ((590, 1050, 0), (680, 1050, 0), (560, 1050, 0),  # the median jumps +-90 um, the eye is still
                          (590, 1140, 0),  # the RPE jumps 90 um, the eye does not: implausible
                          (590, 1090, 40), (590, 1120, 70)):  # the whole eye moves 40 then 30 um more
        rec["flags"] = F_LAYERS_FOUND | F_NEEDLE_FOUND
        rec["ilm_median_z_m"] = med * um
        rec["rpe_z_m"] = rpe * um
        rec["mo_flags"] = MO_VALID
        rec["mo_z_m"], rec["mo_a1_m"], rec["mo_a2_m"] = (eye - 5) * um, 3 * um, 2 * um
        perc._plausibility(rec)
        seen.append(bool(int(rec["flags"]) & F_IMPLAUSIBLE))
    assert seen == [False, False, False, True, False, False]
    # without a model (motion.enabled off): the median ILM again, from a new reference
    rec["mo_flags"] = 0
    for med, rpe, want in ((590, 1050, False), (590, 1140, True)):
        rec["flags"] = F_LAYERS_FOUND | F_NEEDLE_FOUND
        rec["ilm_median_z_m"], rec["rpe_z_m"] = med * um, rpe * um
        perc._plausibility(rec)
        assert bool(int(rec["flags"]) & F_IMPLAUSIBLE) is want
    perc.reset()


def test_one_wrong_rpe_that_passes_does_not_become_the_reference(perc):
    """A band taken for the RPE 17 rows (56 um) above it passes the 60 um rule once; the right RPE of the next
    frames is then judged against the median of the last plausible frames, not against that wrong value (one
    eye of the breathing + heartbeat campaign stopped on NO_LAYERS so: three right frames flagged in a row)."""
    um = 3.3
    perc.reset()
    rec = empty_estimate()
    seen = []
    for rpe_row in (345.4, 343.8, 346.1, 345.4, 328.5, 346.9, 349.1, 347.2):
        rec["flags"] = F_LAYERS_FOUND | F_NEEDLE_FOUND
        rec["ilm_median_z_m"] = 141.5 * um * 1e-6
        rec["rpe_z_m"] = rpe_row * um * 1e-6
        perc._plausibility(rec)
        seen.append(bool(int(rec["flags"]) & F_IMPLAUSIBLE))
    assert seen == [False] * 8
    perc.reset()
