"""Eyes for the lockstep harness (``protocols.Eye``) besides the simulated one (``retinject.drivers.sim.tissue.Tissue``).

``RigidEye``: flat rigid layers (no dent, no puncture), optionally moving axially: fast and deterministic, for
control tests.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np


class RigidEye:
    """A stand-in for ``retinject.drivers.sim.tissue.Tissue`` with flat, rigid layers (no dent, no puncture):
    ILM at ``ilm_z_m + offset(t)``, RPE ``thickness_m`` below. ``offset_m`` (a float or a function of t in s)
    moves both layers, for envelope and hold tests. Same duck interface as Tissue."""

    def __init__(self, geom, ilm_z_m: float = 0.6e-3, thickness_m: float = 0.49e-3, start_height_m: float = 0.2e-3,
                 offset_m=0.0) -> None:
        self.geom = geom
        self.ilm0 = float(ilm_z_m)
        self.thick = float(thickness_m)
        x0 = 0.42 * geom.n_ascans * geom.spacing.lateral_m
        self.tip0_xyz_m = np.array([x0, 0.0, self.ilm0 - start_height_m])
        self.offset_m = offset_m
        self.reset()

    def reset(self) -> None:
        self.t_s = 0.0
        self.tip = self.tip0_xyz_m.copy()

    def _off(self) -> float:
        return self.eye_motion(self.t_s)

    def eye_motion(self, t_s: float) -> float:
        """Axial offset of both layers at ``t_s`` (m)."""
        o = self.offset_m
        return float(o(t_s)) if callable(o) else float(o)

    def advance(self, t_s: float, tip_xyz_m) -> None:
        self.t_s = float(t_s)
        self.tip = np.asarray(tip_xyz_m, dtype=np.float64).copy()

    def layer_rows(self, ilm_out, rpe_out) -> None:
        ax = self.geom.spacing.axial_m
        o = self._off()
        ilm_out[...] = (self.ilm0 + o) / ax
        rpe_out[...] = (self.ilm0 + o + self.thick) / ax

    def ground_truth(self):
        ilm = self.ilm0 + self._off()
        rpe = ilm + self.thick
        z = float(self.tip[2])
        return SimpleNamespace(t_s=self.t_s, tip_xyz_m=tuple(float(v) for v in self.tip), tip_slice=2,
                               tip_ascan=float(self.tip[0]) / self.geom.spacing.lateral_m, ilm_z_m=ilm, rpe_z_m=rpe,
                               thickness_m=self.thick, rel_depth=(z - ilm) / self.thick, punctured=z > ilm)
