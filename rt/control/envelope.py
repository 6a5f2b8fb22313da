"""The safety envelope: checked every control cycle, independent of the velocity law.

``Envelope.check`` returns a ``Reason`` (0 = inside the envelope) and whether the stop must back off;
the controller turns a non-zero reason into a jerk-limited stop (STOPPING -> FAULT). Rules, in order:

1. drives: feedback says a drive is not enabled / faulted (the drive's own reason is kept), or the
   feedback is not finite;
2. overrun storm: more missed control periods in the last second than ``safety.max_overruns_per_s``;
3. image-guided states only: no estimate, or the estimate in use older than
   ``max_estimate_age_frames`` frame periods -> ESTIMATE_STALE; ``max_invalid_frames`` consecutive
   invalid estimates -> the invalidity's reason (NO_NEEDLE, NO_LAYERS, BAD_FRAME, ESTIMATE_INVALID);
   the retina jumped more than ``max_eye_jump`` between frames -> EYE_JUMP; the tip in the images did not
   move as the robot moved it (the controller's ``image_stuck``: a frozen image stream) -> IMAGE_NOT_FOLLOWING. An estimate whose tip or layer
   confidence is below ``min_tip_confidence`` / ``min_layer_confidence`` (``trusted``) is treated like a stale
   one: the controller does not take it, so the last trusted estimate ages into ESTIMATE_STALE;
4. in tissue: predicted relative depth beyond ``max_rel_depth`` -> MAX_REL_DEPTH, or predicted tip within
   ``min_rpe_distance`` of the RPE -> RPE_PROXIMITY (both back off);
5. travel beyond ``max_insertion`` past the ILM contact point -> MAX_INSERTION.

With motion compensation, ``motion_check`` (every cycle, image-guided states): the predicted retina motion's
standard deviation beyond ``safety.max_motion_sigma_um`` (the motion model coasting without measurements)
-> MOTION_UNCERTAIN.

Speed clamping (``clamp``) is the sixth rule: any commanded speed above ``v_limit`` is clamped and the
clamp recorded in the command flags.
"""
from __future__ import annotations

from retinject.vocab.states import Reason, State

from .params import EnvelopeParams
from .supervisor import IMAGE_GUIDED, IN_TISSUE

_R_DRIVE = int(Reason.DRIVE_FAULT)
_R_OVERRUN = int(Reason.OVERRUN)
_R_STALE = int(Reason.ESTIMATE_STALE)
_R_EYE = int(Reason.EYE_JUMP)
_R_DEPTH = int(Reason.MAX_REL_DEPTH)
_R_RPE = int(Reason.RPE_PROXIMITY)
_R_INS = int(Reason.MAX_INSERTION)
_R_MOTION = int(Reason.MOTION_UNCERTAIN)
_R_IMAGE = int(Reason.IMAGE_NOT_FOLLOWING)
_INIT = int(State.INIT)


class Envelope:
    """Limits from an ``EnvelopeParams`` record (``retinject.rt.control.params``, SI) and the frame period (s) that the
    estimate-age limit is counted in."""

    def __init__(self, params: EnvelopeParams, frame_period_s: float) -> None:
        if not isinstance(params, EnvelopeParams):
            raise TypeError(f"Envelope takes an EnvelopeParams record (EnvelopeParams.from_config(cfg)), got {type(params).__name__}")
        if not (frame_period_s > 0):
            raise ValueError(f"frame period must be positive, got {frame_period_s!r} s")
        sf = params
        self.max_age_ns = int(round(sf.max_estimate_age_frames * frame_period_s * 1e9))
        self.max_invalid = int(sf.max_invalid_frames)
        self.max_rel_depth = float(sf.max_rel_depth)
        self.min_rpe_distance = float(sf.min_rpe_distance_m)
        self.max_insertion = float(sf.max_insertion_m)
        self.v_limit = float(sf.v_limit_m_s)
        self.max_overruns = int(sf.max_overruns_per_s)
        self.min_tip_conf = float(sf.min_tip_confidence)
        self.min_layer_conf = float(sf.min_layer_confidence)
        self.max_motion_var = float(sf.max_motion_sigma_m) ** 2

    def trusted(self, tip_conf: float, ilm_conf: float, rpe_conf: float) -> bool:
        """True if the estimate's tip and layers are confident enough to steer by (False for NaN); an untrusted
        estimate is handled as a stale one (not taken; the trusted one in use ages)."""
        return (tip_conf >= self.min_tip_conf and ilm_conf >= self.min_layer_conf
                and rpe_conf >= self.min_layer_conf)

    def check(self, state: int, drives_ok: int, drive_reason: int, fb_finite: bool, overruns: int,
              has_est: bool, age_ns: int, invalid_count: int, invalid_reason: int, eye_jump: bool,
              rel_depth: float, rpe_gap_m: float, contacted: bool, travel_m: float, image_stuck: bool = False):
        """(reason, back_off) for this cycle; reason 0 when every rule holds."""
        if state != _INIT:
            if not drives_ok:
                return (drive_reason if drive_reason else _R_DRIVE), False
            if not fb_finite:
                return _R_DRIVE, False
        if overruns > self.max_overruns:
            return _R_OVERRUN, False
        if state in IMAGE_GUIDED:
            if not has_est or age_ns > self.max_age_ns:
                return _R_STALE, False
            if invalid_count >= self.max_invalid:
                return invalid_reason, False
            if eye_jump:
                return _R_EYE, False
            if image_stuck:
                return _R_IMAGE, False
        if state in IN_TISSUE and has_est:
            if rel_depth > self.max_rel_depth:
                return _R_DEPTH, True
            if rpe_gap_m < self.min_rpe_distance:
                return _R_RPE, True
        if contacted and state in IN_TISSUE and travel_m > self.max_insertion:
            return _R_INS, False
        return 0, False

    def motion_check(self, state: int, motion_var_m2: float) -> int:
        """MOTION_UNCERTAIN in an image-guided state when the motion prediction's variance (m^2) exceeds the
        bound (NaN: no model, also a violation), else 0."""
        if state in IMAGE_GUIDED and not (motion_var_m2 <= self.max_motion_var):
            return _R_MOTION
        return 0

    def depth_violated(self, rel_depth: float, rpe_gap_m: float) -> int:
        """Rule 4 alone (used while already stopping): the reason, or 0."""
        if rel_depth > self.max_rel_depth:
            return _R_DEPTH
        if rpe_gap_m < self.min_rpe_distance:
            return _R_RPE
        return 0

    def clamp(self, v: float) -> float:
        """``v`` limited to +/- v_limit (m/s)."""
        lim = self.v_limit
        if v > lim:
            return lim
        if v < -lim:
            return -lim
        return v
