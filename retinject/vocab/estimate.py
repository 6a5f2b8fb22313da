"""The estimate record: what perception publishes per B5-scan and control consumes.

A fixed-layout numpy structured dtype so one record can live in a shared-memory seqlock slot.
Depths ``*_z_m`` are scan coordinates in metres (+z deeper, see ``retinject.vocab.scan``); rows are in
(sub-pixel) row units of the scan. Times are ``time.monotonic_ns`` (or the injected clock's) ns.
``t_acq_ns`` is the middle of the frame's acquisition: every consumer judges age from it.
"""
from __future__ import annotations

import numpy as np

# flags (bit field in ``flags``)
F_NEEDLE_FOUND = 1 << 0  # a needle line was fitted and a tip picked
F_LAYERS_FOUND = 1 << 1  # ILM and RPE found (observed or inpainted) at the tip A-scan
F_ILM_INPAINTED = 1 << 2  # ILM at the tip A-scan is filled, not observed
F_RPE_INPAINTED = 1 << 3  # RPE at the tip A-scan is filled, not observed
F_BAD_INPUT = 1 << 4  # frame rejected (shape/dtype/NaN/blank/saturated)
F_SEG_EMPTY = 1 << 5  # segmentation produced no usable classes
F_TIP_ABOVE_ILM = 1 << 6  # tip is above the ILM (relative depth < 0)
F_IMPLAUSIBLE = 1 << 7  # layers found but implausible against the previous frames (F_LAYERS_FOUND cleared)
F_TIP_EXTENDED = 1 << 8  # the tip's end rests on other slices' needle evidence than the chosen slice's own

#: per-quantity confidences (0..1; 0 where not estimated): ``tip_conf`` the needle's support (points on the line,
#: slices seeing it, whether its end is the chosen slice's own), ``ilm_conf`` / ``rpe_conf`` 1 where the layer is
#: observed at the tip A-scan, decaying with the distance to the nearest observation where it is filled. The
#: safety envelope treats an estimate whose tip or layer confidence is below its limit like a stale one.
CONFIDENCE_FIELDS = ("tip_conf", "ilm_conf", "rpe_conf")

# motion model bits (``mo_flags``, see ``retinject.rt.motion``)
MO_VALID = 1 << 0  # the mo_* model fields hold a model
MO_READY = 1 << 1  # warmed up: frequencies acquired over motion.warmup_s, variance within bounds
MO_LOCK1 = 1 << 2  # oscillator 1 locked onto a significant component
MO_LOCK2 = 1 << 3  # oscillator 2 locked
MO_JUMP = 1 << 4  # an abrupt eye jump was absorbed in this frame
MO_REJECTED = 1 << 5  # this frame's motion measurement was missing or rejected (the model coasts)

ESTIMATE_DTYPE = np.dtype(
    [
        ("frame_seq", np.int64),  # frame number from the OCT source (monotonic)
        ("t_acq_ns", np.int64),  # middle of acquisition
        ("t_frame_done_ns", np.int64),  # frame fully available to perception
        ("t_seg_done_ns", np.int64),  # segmentation finished
        ("t_geom_done_ns", np.int64),  # geometry finished
        ("t_pub_ns", np.int64),  # published
        ("flags", np.uint32),
        ("tip_slice", np.int32),
        ("tip_ascan", np.float64),  # A-scan index of the tip (sub-pixel)
        ("tip_row", np.float64),  # row of the tip
        ("ilm_row", np.float64),  # ILM row at the tip A-scan (of the tip slice)
        ("rpe_row", np.float64),  # RPE row at the tip A-scan
        ("tip_z_m", np.float64),
        ("ilm_z_m", np.float64),
        ("rpe_z_m", np.float64),
        ("thickness_m", np.float64),  # rpe_z - ilm_z at the tip A-scan
        ("rel_depth", np.float64),  # (tip - ilm) / (rpe - ilm); < 0 above the ILM
        ("target_p", np.float64),  # p used for target fields below (perception's configured p)
        ("target_z_m", np.float64),  # L_target = ilm + p * (rpe - ilm)
        ("dist_m", np.float64),  # signed target_z - tip_z: > 0 target still below the tip
        ("ilm_median_z_m", np.float64),  # median ILM depth over the frame (motion compensation)
        ("ilm_conf_m", np.float64),  # distance from the tip A-scan to the nearest observed ILM point (0 = observed)
        ("rpe_conf_m", np.float64),  # same for the RPE
        ("confidence", np.float64),  # 0..1 overall (tip_conf * ilm_conf * rpe_conf)
        ("n_needle_points", np.int32),
        ("n_inliers", np.int32),
        ("tip_conf", np.float64),  # 0..1, see CONFIDENCE_FIELDS
        ("ilm_conf", np.float64),
        ("rpe_conf", np.float64),
        # retina axial motion model (``retinject.rt.motion``): eye offset m(t) relative to the estimator's reference,
        # m(t) = z + v (t - t_ref) + sum_k g_k Re((a_k + i b_k) exp(i w_k (t - t_ref))), variance var + rate (t - t_ref)
        ("mo_flags", np.uint32),  # MO_* bits
        ("mo_n_slices", np.int32),  # slices of this frame that gave a motion measurement
        ("mo_t_ref_ns", np.int64),  # time the model refers to (last measurement used), 0 = none
        ("mo_z_m", np.float64),  # slow drift part at t_ref
        ("mo_v_m_s", np.float64),  # its velocity
        ("mo_a1_m", np.float64),  # oscillator 1 (breathing band) phasor at t_ref
        ("mo_b1_m", np.float64),
        ("mo_w1_rad_s", np.float64),
        ("mo_g1", np.float64),  # its compensation gain 0..1 (0: not trackable, leave alone)
        ("mo_a2_m", np.float64),  # oscillator 2 (heartbeat band)
        ("mo_b2_m", np.float64),
        ("mo_w2_rad_s", np.float64),
        ("mo_g2", np.float64),
        ("mo_var_m2", np.float64),  # variance of m(t_ref)
        ("mo_var_rate_m2_s", np.float64),  # growth of that variance per second of coasting
        ("mo_pvv_m2_s2", np.float64),  # variance of the drift velocity (growth ~ dt^2)
        ("mo_meas_z_m", np.float64),  # this frame's measured offset (mean over its slices), NaN when none
        ("mo_pred_err_m", np.float64),  # this frame's measurement minus the previous frame's prediction of it
    ],
    align=True,
)


def target_layer_z(ilm_z_m: float, thickness_m: float, p: float) -> float:
    """Depth of the virtual target layer (m, scan z): ``L_target = ilm + p (rpe - ilm)`` with ``thickness_m`` =
    rpe - ilm and the relative depth ``p`` (0 ILM, 1 RPE). The one definition that perception (the Numba
    kernel writes the same expression into ``target_z_m``), control, the harness and the scores share."""
    return ilm_z_m + p * thickness_m


def empty_estimate() -> np.ndarray:
    """One zeroed record (shape ()), NaN for all float fields except the confidences (0), frame_seq -1."""
    rec = np.zeros((), dtype=ESTIMATE_DTYPE)
    for name in ESTIMATE_DTYPE.names:
        if ESTIMATE_DTYPE[name].kind == "f" and name not in CONFIDENCE_FIELDS:
            rec[name] = np.nan
    rec["frame_seq"] = -1
    rec["tip_slice"] = -1
    return rec


def estimate_valid(rec) -> bool:
    """Needle and layers found and the frame not rejected."""
    f = int(rec["flags"])
    return bool(f & F_NEEDLE_FOUND) and bool(f & F_LAYERS_FOUND) and not (f & F_BAD_INPUT)
