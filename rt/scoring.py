"""One score for an insertion: final error, success, RPE breach, band. The daemon's summary, the lockstep
harness and the real-time trials all use it (``InsertionScore``), so "success" means the same everywhere.

Fed with ground-truth samples (the lockstep harness: every control period; the daemon: every simulated frame
while holding or injecting, plus the world's own running extremes), in the order they were taken:

* ``final_error_um``: |tip - L_target| (true, axial) at the last sample of the injection (state INJECT),
  ``L_target = ILM + p (RPE - ILM)`` of the deformed tissue under the tip (``target_layer_z``);
  ``final_error_signed_um`` (+ = too deep), ``final_error_pct`` of the local retina thickness there. None when
  there was no injection (``hold_error_um``: the last sample while holding, for the record);
* ``success``: the injection ran to the end (pump DONE -> INJECTED), and during the whole injection the tip was
  inside the retina (0 < relative depth < 1) and within ``band_um`` (default ``BAND_UM`` = 30 um, the anatomical
  target band the paper cites as 25-30 um) of ``L_target``, and the tip never reached the RPE;
* ``rpe_breach``: the tip reached (or passed) the deformed RPE at any sample (``min_rpe_margin_um`` <= 0).
"""
from __future__ import annotations

import math

from retinject.vocab.estimate import target_layer_z
from retinject.vocab.states import State

BAND_UM = 30.0  # the anatomical target band around L_target (paper: 25-30 um)
_INJECT = int(State.INJECT)
_INJECTED = int(State.INJECTED)
_HOLDING = (int(State.HOLD), int(State.INJECT), int(State.INJECTED))


class InsertionScore:
    """Accumulates one insertion's ground truth (m) and scores it (``result()``). ``p``: the target relative
    depth of the insertion; ``band_um``: the success band around the target layer."""

    def __init__(self, p: float, band_um: float = BAND_UM) -> None:
        if not (0.0 < p < 1.0 and band_um > 0.0):
            raise ValueError(f"target p {p!r} must be within (0, 1) and the band {band_um!r} um positive")
        self.p = float(p)
        self.band_um = float(band_um)
        self._band = self.band_um * 1e-6
        self.injected = False
        self.n_inject = 0
        self.inj_err_abs_max = -math.inf
        self.inside = True
        self.last_inject = None  # (err, thickness, rel_depth) of the last INJECT sample
        self.last_hold = None  # the same while holding
        self.min_margin = math.inf
        self.max_rel = -math.inf

    def saw(self, state: int) -> None:
        """A state the insertion was in (the daemon sees INJECTED in its cycle telemetry, not in a truth sample)."""
        if int(state) == _INJECTED:
            self.injected = True

    def sample(self, state: int, tip_z_m: float, ilm_z_m: float, rpe_z_m: float, thickness_m: float,
               rel_depth: float) -> float:
        """One ground-truth sample in supervisor ``state``; returns the axial error tip - L_target (m)."""
        err = tip_z_m - target_layer_z(ilm_z_m, thickness_m, self.p)
        st = int(state)
        if st == _INJECT:
            self.n_inject += 1
            a = err if err >= 0.0 else -err
            if a > self.inj_err_abs_max:
                self.inj_err_abs_max = a
            if not 0.0 < rel_depth < 1.0:
                self.inside = False
            self.last_inject = (err, thickness_m, rel_depth)
        elif st == _INJECTED:
            self.injected = True
        if st in _HOLDING:
            self.last_hold = (err, thickness_m, rel_depth)
        margin = rpe_z_m - tip_z_m
        if margin < self.min_margin:
            self.min_margin = margin
        if rel_depth > self.max_rel:
            self.max_rel = rel_depth
        return err

    def extremes(self, min_rpe_margin_m: float, max_rel_depth: float) -> None:
        """Running extremes that a source tracked itself between the samples (the simulated world's)."""
        if min_rpe_margin_m < self.min_margin:
            self.min_margin = float(min_rpe_margin_m)
        if max_rel_depth > self.max_rel:
            self.max_rel = float(max_rel_depth)

    @property
    def rpe_breach(self) -> bool:
        return self.min_margin <= 0.0

    def result(self) -> dict:
        """The score (lengths um): see the module docstring."""
        li, lh = self.last_inject, self.last_hold
        in_band = self.n_inject > 0 and self.inj_err_abs_max <= self._band
        inside = self.n_inject > 0 and self.inside
        seen = math.isfinite(self.min_margin)
        return {
            "injected": bool(self.injected),
            "final_error_um": abs(li[0]) * 1e6 if li else None,
            "final_error_signed_um": li[0] * 1e6 if li else None,
            "final_error_pct": abs(li[0]) / li[1] * 100.0 if li else None,
            "thickness_um": li[1] * 1e6 if li else None,
            "final_rel_depth": li[2] if li else None,
            "hold_error_um": abs(lh[0]) * 1e6 if lh else None,
            "inject_err_abs_max_um": float(self.inj_err_abs_max * 1e6) if self.n_inject else None,
            "inside_during_injection": bool(inside),
            "in_band_during_injection": bool(in_band),
            "band_um": self.band_um,
            "rpe_breach": bool(self.rpe_breach),
            "min_rpe_margin_um": self.min_margin * 1e6 if seen else None,
            "max_rel_depth": self.max_rel if math.isfinite(self.max_rel) else None,
            "success": bool(self.injected and inside and in_band and not self.rpe_breach),
        }
