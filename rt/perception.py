"""One B5-scan -> one estimate: input checks, ONNX segmentation, Numba geometry, timestamps.

Used by the perception process (real time) and by lockstep trials (simulated clock); it allocates nothing
per frame after ``warmup()``. Bad frames never raise: they produce an estimate flagged ``F_BAD_INPUT``
(wrong shape/dtype - the segmenter takes uint8, or float32 in [0, 1] - NaN/inf, blank, saturated, a missing
slice, or anything else the segmenter refuses with ``ScanError``) with the reason in ``last_error``.

Retina motion: after the geometry, ``retinject.rt.motion.MotionEstimator`` measures the eye's axial offset from the
observed layers away from the needle and publishes its model in the ``mo_*`` fields (rejected frames: the
coasting model). Its filter and frequency search run as Numba kernels on preallocated scratch and allocate
nothing per frame either (``tests/test_motion_alloc.py``); the frequency acquisition, every
``motion.acquire_every`` frames, is its longest step.
``motion_blind`` (the fault suite's ``perc_motion_blind``): no motion measurement any more, the model coasts
while the needle and layers are still estimated.

Temporal plausibility: the RPE barely moves under the needle (it is the stiff bottom of the retina), and
whole-eye motion moves it together with the rest of the retina. So the RPE depth at the tip, measured from
the eye's axial position (which cancels eye motion), may differ by at most ``geometry.max_rpe_jump_um`` from
the median of the last ``RPE_REF_FRAMES`` plausible frames (a median, so that one wrong value that passed
does not judge the next right ones). The eye's position is the motion model's (``mo_*``: per-column offsets
of each slice's layers against a reference profile, away from the needle); only without a model
(``motion.enabled`` off, or before its first measurement) is it the frame's median ILM depth. The median
alone is not a position: with a tilted ILM it moves with the columns the segmentation happens to label (26
rows, 86 um, between two frames of one still eye with ``sim.randomize_appearance``, against a 60 um bound). A
frame that breaks the rule (a segmentation outlier, e.g. a bright band taken for the RPE) has
``F_LAYERS_FOUND`` cleared and ``F_IMPLAUSIBLE`` set, so that the controller skips it (and stops after
``safety.max_invalid_frames`` of them). After three implausible frames in a row the new value becomes the
reference (the controller has stopped by then).
"""
from __future__ import annotations

import math

import numpy as np

from retinject.vocab.estimate import (ESTIMATE_DTYPE, F_BAD_INPUT, F_IMPLAUSIBLE, F_LAYERS_FOUND, F_SEG_EMPTY, MO_VALID,
                                      empty_estimate)
from retinject.vocab.scan import ScanError, ScanGeometry, validate_volume

# Frame-level sanity thresholds on the mean intensity of a subsample (uint8 scale).
BLANK_MEAN = 1.0  # all (or nearly all) zeros
SATURATED_MEAN = 250.0  # nearly all 255
SLICE_BLANK_STD = 0.5  # a slice with no structure at all (dropped slice)
RPE_REF_FRAMES = 5  # the RPE plausibility reference: the median of this many last plausible frames
INPUT_DTYPES = (np.dtype(np.uint8), np.dtype(np.float32))  # what the segmenter takes (floats in [0, 1])


class Perception:
    """Segmenter + geometry for one configured scan geometry. ``process`` fills ``out`` in place."""

    def __init__(self, cfg, geom: ScanGeometry | None = None, segmenter=None, geometry=None) -> None:
        from retinject.rt.geometry.pipeline import Geometry

        self.cfg = cfg
        self.geom = geom or cfg.scan_geometry()
        if segmenter is None:
            from retinject.rt.segmenter import Segmenter

            segmenter = Segmenter.from_config(cfg)
        self.segmenter = segmenter
        self.geometry = geometry or Geometry(self.geom, cfg)
        self.target_p = float(cfg.control.target_p)
        self.last_error = ""
        self.last_labels = None
        self._blank = empty_estimate()
        self.max_rpe_jump = float(cfg.geometry.max_rpe_jump_um) * 1e-6
        self._ref_hist = np.full(RPE_REF_FRAMES, np.nan)  # the last plausible (rpe_z - eye position) values, m
        self._ref_n = 0  # how many of them are held
        self._ref_k = 0  # where the next one goes
        self._ref_scratch = np.zeros(RPE_REF_FRAMES)
        self._ref_src = 0  # what that eye position was: 1 the motion model, 2 the median ILM
        self._n_implausible = 0
        self.implausible = 0  # frames rejected so far
        from retinject.rt.motion import MotionEstimator

        self.motion = MotionEstimator(cfg, self.geom)  # the retina's axial motion (mo_* fields)
        self.motion_blind = False  # True: no motion measurement (fault injection), the model coasts

    def warmup(self) -> None:
        """Compile/run every kernel once on a synthetic frame (numba cache loads take ~0.2 s each)."""
        self.segmenter.warmup()
        self.geometry.warmup()
        rec = np.zeros((), ESTIMATE_DTYPE)
        vol = np.zeros(self.geom.shape, np.uint8)
        vol[:, self.geom.n_rows // 3 :, :] = 60
        self.process(vol, 0, 0, rec, None)
        self.motion.warmup()  # its kernels compiled; the warm-up frames are forgotten

    def check_frame(self, vol) -> str:
        """'' if the frame is usable, else why not."""
        try:
            validate_volume(vol, self.geom, what="B5-scan")
        except ScanError as e:
            return str(e)
        if vol.dtype not in INPUT_DTYPES:  # e.g. float64 in [0, 1]: a valid volume, not one the network takes
            return (f"B5-scan: dtype {vol.dtype} is not taken by the segmenter (uint8, or float32 in [0, 1]; "
                    "convert with .astype(numpy.float32))")
        if vol.dtype != np.uint8:
            return ""  # float frames in [0,1] are validated above; sanity below is for uint8 streams
        sub = vol[:, ::16, ::16]
        m = float(sub.mean())
        if m < BLANK_MEAN:
            return f"B5-scan is blank (mean intensity {m:.2f})"
        if m > SATURATED_MEAN:
            return f"B5-scan is saturated (mean intensity {m:.1f})"
        for s in range(sub.shape[0]):
            if float(sub[s].std()) < SLICE_BLANK_STD:
                return f"B5-scan slice {s} carries no signal (missing slice)"
        return ""

    def reset(self) -> None:
        """Forget the temporal reference (a new insertion or a new eye)."""
        self._ref_n = self._ref_k = 0
        self._ref_src = 0
        self._n_implausible = 0
        self.motion_blind = False  # a fault of the last insertion is not carried into the next
        self.motion.reset()

    @staticmethod
    def _eye_position(out) -> tuple[float, int]:
        """(the eye's axial position for this frame (m), its source: 1 the motion model, 2 the median ILM, 0 none)."""
        if int(out["mo_flags"]) & MO_VALID:
            z = float(out["mo_z_m"]) + float(out["mo_a1_m"]) + float(out["mo_a2_m"])  # the model at its t_ref
            if math.isfinite(z):
                return z, 1
        z = float(out["ilm_median_z_m"])
        return (z, 2) if math.isfinite(z) else (math.nan, 0)

    def _plausibility(self, out) -> None:
        f = int(out["flags"])
        if not f & F_LAYERS_FOUND:
            return
        eye, src = self._eye_position(out)
        rel = float(out["rpe_z_m"]) - eye
        if not math.isfinite(rel):
            return
        if src != self._ref_src:  # positions from different sources do not compare: a new reference
            self._ref_src = src
            self._ref_n = self._ref_k = 0
        ref = self._ref_median()
        if math.isfinite(ref) and abs(rel - ref) > self.max_rpe_jump and self._n_implausible < 3:
            self._n_implausible += 1
            self.implausible += 1
            out["flags"] = (f & ~F_LAYERS_FOUND) | F_IMPLAUSIBLE
            return
        if self._n_implausible >= 3:  # a persistent change: it becomes the reference
            self._ref_n = self._ref_k = 0
        self._n_implausible = 0
        self._ref_hist[self._ref_k] = rel
        self._ref_k = (self._ref_k + 1) % RPE_REF_FRAMES
        self._ref_n = min(self._ref_n + 1, RPE_REF_FRAMES)

    def _ref_median(self) -> float:
        """The median of the plausible values held (NaN: none): one wrong value that passed (a band taken for
        the RPE, 17 rows off, inside ``max_rpe_jump``) does not become the reference that the next right
        ones are judged by."""
        n = self._ref_n
        if n == 0:
            return math.nan
        a = self._ref_scratch
        a[:n] = self._ref_hist[:n]
        a[:n].sort()
        m = n // 2
        return float(a[m]) if n % 2 else 0.5 * float(a[m - 1] + a[m])

    def _reject(self, out, why: str, flags: int, frame_seq: int, t_acq_ns: int, t0: int, t1: int) -> bool:
        """A frame that gives no estimate: NaN record with ``flags`` and the times, reason in ``last_error``."""
        self.last_error = why
        out[...] = self._blank
        out["flags"] = flags
        out["frame_seq"] = frame_seq
        out["t_acq_ns"] = t_acq_ns
        out["t_frame_done_ns"] = t0
        out["t_seg_done_ns"] = t1
        out["t_geom_done_ns"] = t1
        self.motion.publish(out)  # the motion model coasts
        return False

    def process(self, vol, t_acq_ns: int, frame_seq: int, out, clock) -> bool:
        """Fill ``out`` (ESTIMATE_DTYPE, 0-d or a shared-memory view). Returns True if the estimate is usable."""
        now = clock.now_ns if clock is not None else (lambda: 0)
        t0 = now()
        err = self.check_frame(vol)
        if err:
            return self._reject(out, err, F_BAD_INPUT, frame_seq, t_acq_ns, t0, t0)
        try:
            labels = self.segmenter.segment(vol)
        except ScanError as e:  # whatever else the segmenter refuses: flagged, never raised
            return self._reject(out, str(e), F_BAD_INPUT, frame_seq, t_acq_ns, t0, now())
        self.last_labels = labels
        t1 = now()
        if not getattr(self.segmenter, "usable", True):  # the segmenter's own no-signal verdict
            return self._reject(out, f"segmenter: {self.segmenter.reason}", F_BAD_INPUT | F_SEG_EMPTY, frame_seq,
                                t_acq_ns, t0, t1)
        geo_ok = self.geometry.run(
            labels,
            out,
            intensities=vol,
            row_scale=self.segmenter.row_scale,
            col_scale=self.segmenter.col_scale,
            target_p=self.target_p,
        )
        t2 = now()
        out["frame_seq"] = frame_seq
        out["t_acq_ns"] = t_acq_ns
        out["t_frame_done_ns"] = t0
        out["t_seg_done_ns"] = t1
        out["t_geom_done_ns"] = t2
        if int(out["n_needle_points"]) == 0 and not (int(out["flags"]) & 0x3):
            out["flags"] = int(out["flags"]) | F_SEG_EMPTY
        if geo_ok is not False and getattr(labels, "ndim", 0) == 3 and not self.motion_blind:
            self.motion.update(out, self.geometry, self.segmenter.col_scale, t_acq_ns, labels.shape[-1])
        else:  # labels the geometry rejected: no motion measurement, the model coasts
            self.motion.publish(out)
        self._plausibility(out)  # (after the motion model: it gives the eye's position)
        self.last_error = ""
        return True
