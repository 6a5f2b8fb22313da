"""The simulated eye: ILM and RPE surfaces and their deformation by the needle.

API (stable; used by the OCT renderer, the simulated world and control tests)::

    p = EyeParams.default()            # a typical eye; EyeParams.sample(rng) draws a random one
    t = Tissue(p, geom, tip0_xyz_m=None, angle_deg=45.0)   # deterministic: no seed, randomness is in p
    t.rest_z(x_m, y_m), t.eye_motion(t_s), t.reset(), t.punctured, t.indentation_m
    t.tip0_xyz_m                       # (3,) m, a sensible needle start above the ILM
    t.travel_to_rel_depth(0.6)         # m of travel along the needle axis from tip0 to that rest depth
    t.advance(t_s, tip_xyz_m)          # step the deformation state to time t_s (s, non-decreasing)
    t.layer_rows(ilm_out, rpe_out, slice_index=None)   # fill (n_slices, n_ascans) float64 rows (deformed)
    t.layer_z(x_m, y_m)                # deformed (ilm_z, rpe_z) in m at arbitrary points
    gt = t.ground_truth()              # GroundTruth at the last advance(); gt.as_dict() for JSON

Coordinates are the scan's (``retinject/vocab/scan.py``): x = ascan * lateral, y = (slice - (n-1)/2) * slice spacing,
z = row * axial, +z deeper; all SI (m, s). The needle advances along u = (cos a, 0, sin a).

Model (documented so that tests and control can reason about it):

* Rest surfaces: ILM z(x, y) = ilm_center + tilt_x (x - xc) + tilt_y y - curvature/2 ((x - xc)^2 + y^2)
  + a smooth undulation; RPE = ILM + thickness(x), thickness with a lateral slope and undulation.
  Positive curvature: a bowl, edges higher (smaller z) than the centre, as the posterior pole looks in OCT.
* Whole-eye axial motion m(t) (breathing + heartbeat sinusoids, off by default) shifts ILM and RPE alike.
* Before puncture the tip, once below the moving rest ILM, drags the ILM with it: indentation
  D = tip_z - (ILM_rest(tip xy) + m). The ILM dent is A * g(x - xc, y - yc) centred under the tip with
  A = D, so the ILM under the tip is exactly at the tip (contact); g is a blend of a Gaussian and a pointed
  exponential (``hook_sharpness``) of width ``dent_width_m``: the "hook" that ends at the needle.
  The RPE moves ``rpe_coupling`` times as much, over a wider footprint (``rpe_width_factor``); the retina in
  between is compressed (compression ratio under the tip = 1 - rpe_coupling).
* Puncture when D exceeds ``puncture_depth_m``. From then on the dent stays centred at the hole and its
  amplitude recoils: a fraction ``bounce_fraction`` of it springs back with time constant ``bounce_tau_s``
  (bounce-back), the rest relaxes with ``relax_tau_s`` down to ``residual_fraction`` of the puncture dent
  (tissue held by friction around the shaft), plus ``friction_drag`` times how far the tip has gone deeper
  than the hole (the rim dragged along the shaft; capped at the puncture dent). The tip moves freely inside.
  With little bounce-back and a large residual (``EyeParams.sample`` draws such "hooked" eyes, ``P_HOOKED``) the
  ILM stays on the shaft where the needle entered: the hook of the real deep insertions, the needle running on
  tens of A-scans past the ILM crossing. ``bounce_fraction + residual_fraction <= 1``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from numba import njit

from retinject.vocab.scan import ScanGeometry

_ROW = 3.379e-3 / 1024  # reference axial spacing, used only to express calibration figures in rows


MIN_START_ROW = 30  # rows: the needle tip starts at least this far below the top of the scan (~100 um)

@dataclass(frozen=True)
class EyeParams:
    """One simulated eye. Units in the field names/comments; all SI."""

    # --- rest shape ---
    ilm_center_z_m: float = 172 * _ROW  # m, ILM depth at the scan centre (real data: median row ~172)
    thickness_m: float = 148 * _ROW  # m, RPE - ILM at the centre (real data: median 148 rows)
    thickness_slope: float = 0.0  # 1, relative thickness change across the B-scan width
    thickness_undulation: float = 0.02  # 1, relative amplitude of a smooth thickness undulation
    tilt_x: float = 0.04  # 1 (dz/dx), ILM slope along the B-scan (0.2 ~ 250 rows across 4 mm)
    tilt_y: float = 0.0  # 1 (dz/dy), slope across slices
    curvature_m_inv: float = 1.0 / 12e-3  # 1/m, 1/radius of the retina; > 0: edges higher (bowl)
    undulation_amp_m: float = 6e-6  # m, amplitude of a smooth ILM undulation
    undulation_wavelength_m: float = 1.5e-3  # m
    undulation_phase_rad: float = 0.0  # rad
    # --- needle-tissue interaction ---
    puncture_depth_m: float = 90e-6  # m, ILM indentation at which the needle punctures (40-150 um)
    dent_width_m: float = 220e-6  # m, lateral width (sigma) of the ILM dent
    hook_sharpness: float = 0.6  # 1, 0 = Gaussian dent, 1 = pointed (exponential) hook at the tip
    rpe_coupling: float = 0.12  # 1, RPE displacement / ILM displacement under the tip (RPE moves much less)
    rpe_width_factor: float = 2.0  # 1, RPE dent footprint relative to the ILM dent's
    bounce_fraction: float = 0.7  # 1, fraction of the puncture dent that springs back quickly
    bounce_tau_s: float = 0.25  # s, bounce-back (recoil) time constant after puncture
    relax_tau_s: float = 2.5  # s, slow relaxation time constant of the rest of the dent
    residual_fraction: float = 0.1  # 1, dent left around the shaft after relaxation (friction)
    friction_drag: float = 0.08  # 1, extra dent per metre the tip goes deeper than the hole (shaft friction)
    min_thickness_frac: float = 0.25  # 1, the retina is never compressed below this fraction of its thickness
    # --- whole-eye axial motion (off by default) ---
    breathing_amp_m: float = 0.0  # m, axial breathing amplitude
    breathing_hz: float = 0.25  # Hz
    breathing_phase_rad: float = 0.0  # rad
    heartbeat_amp_m: float = 0.0  # m, axial heartbeat amplitude
    heartbeat_hz: float = 1.2  # Hz
    heartbeat_phase_rad: float = 0.0  # rad
    # --- scenario: where the needle starts ---
    start_x_frac: float = 0.42  # 1, tip start x as a fraction of the B-scan width
    start_height_m: float = 300e-6  # m, tip start height above the rest ILM (200-400 um)
    needle_y_m: float = 15e-6  # m, lateral (y) offset of the needle axis from the centre slice

    #: plausible ranges (lo, hi) used by ``sample`` and ``validate``
    RANGES = {
        "ilm_center_z_m": (90 * _ROW, 300 * _ROW),
        "thickness_m": (100 * _ROW, 260 * _ROW),
        "thickness_slope": (-0.12, 0.12),
        "thickness_undulation": (0.0, 0.06),
        "tilt_x": (-0.45, 0.45),
        "tilt_y": (-0.1, 0.1),
        "curvature_m_inv": (-20.0, 130.0),
        "undulation_amp_m": (0.0, 20e-6),
        "undulation_wavelength_m": (0.6e-3, 4e-3),
        "undulation_phase_rad": (0.0, 2 * math.pi),
        "puncture_depth_m": (40e-6, 150e-6),
        "dent_width_m": (120e-6, 400e-6),
        "hook_sharpness": (0.0, 1.0),
        "rpe_coupling": (0.03, 0.25),
        "rpe_width_factor": (1.2, 3.0),
        "bounce_fraction": (0.0, 0.95),
        "bounce_tau_s": (0.08, 0.6),
        "relax_tau_s": (0.8, 6.0),
        "residual_fraction": (0.0, 1.0),
        "friction_drag": (0.0, 0.3),
        "min_thickness_frac": (0.1, 0.5),
        "breathing_amp_m": (0.0, 500e-6),
        "breathing_hz": (0.05, 2.0),
        "breathing_phase_rad": (0.0, 2 * math.pi),
        "heartbeat_amp_m": (0.0, 200e-6),
        "heartbeat_hz": (0.3, 4.0),
        "heartbeat_phase_rad": (0.0, 2 * math.pi),
        "start_x_frac": (0.25, 0.6),
        "start_height_m": (200e-6, 400e-6),
        "needle_y_m": (-60e-6, 60e-6),
    }

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field when a value is not finite or out of its plausible range."""
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"EyeParams.{f.name}={v!r} must be a finite number")
            lo, hi = self.RANGES[f.name]
            if not (lo <= v <= hi):
                raise ValueError(f"EyeParams.{f.name}={v!r} is out of range [{lo:.6g}, {hi:.6g}]")
        if self.bounce_fraction + self.residual_fraction > 1.0 + 1e-12:
            raise ValueError(f"EyeParams.bounce_fraction + residual_fraction = "
                             f"{self.bounce_fraction + self.residual_fraction:.6g} must be <= 1 (parts of one dent)")

    @classmethod
    def default(cls) -> "EyeParams":
        return cls()

    #: probability that a sampled eye's ILM stays hooked onto the shaft after puncture (little bounce-back, most
    #: of the dent held by friction: the ILM bends down and ends at the needle where it entered)
    P_HOOKED = 0.35
    #: probability of a swollen (oedematous) retina, 190-250 rows thick
    P_SWOLLEN = 0.06
    #: reference scan used to keep sampled layers in view: rows, A-scans, axial and lateral spacing (m)
    _REF_ROWS, _REF_WIDTH_M = 1024, 4.0e-3

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "EyeParams":
        """A random eye within plausible ranges, calibrated to DESIGN.md sec. 6 (motion stays off).

        Shapes of the real annotations that it produces often enough to train and test on: thickness 10-90 %
        ~130-170 rows (``P_SWOLLEN`` of eyes 190-250 rows); ILM tilts up to ~0.45 (~270 rows over 600 A-scans),
        kept so that both layers stay inside the reference scan; in ``P_HOOKED`` of eyes the ILM stays hooked
        onto the shaft after the puncture; the needle's slice offset up to 45 um, so that with the 110 um needle
        it is absent from 0, 1 or 2 of the five slices."""
        u = rng.uniform
        R = cls.RANGES

        def clip(name, v):
            lo, hi = R[name]
            return float(min(max(v, lo), hi))

        ilm_c = clip("ilm_center_z_m", rng.normal(180, 28) * _ROW)  # edges higher: median ~172
        if rng.random() < cls.P_SWOLLEN:
            th = clip("thickness_m", u(190, 250) * _ROW)
        else:
            th = clip("thickness_m", 148 * _ROW * math.exp(rng.normal(0.0, 0.1)))
        curv = u(-10.0, 120.0)
        tilt = clip("tilt_x", rng.normal(0, 0.12))
        # keep the layers in view: ILM >= 15 rows from the top, RPE >= 100 rows above the bottom, at the edges
        half = 0.5 * cls._REF_WIDTH_M
        for _ in range(20):
            edges = [ilm_c + tilt * d - 0.5 * curv * d * d for d in (-half, half)]
            if min(edges) >= 15 * _ROW and max(edges) + 1.15 * th <= (cls._REF_ROWS - 100) * _ROW:
                break
            tilt *= 0.85
        hooked = rng.random() < cls.P_HOOKED
        if hooked:
            bounce = u(0.0, 0.3)
            resid = u(0.6, 1.0 - bounce)
            drag = u(0.1, 0.3)
        else:
            bounce = u(0.5, 0.85)
            resid = u(0.0, min(0.2, 1.0 - bounce))
            drag = u(0.0, 0.2)
        return cls(
            ilm_center_z_m=ilm_c,
            thickness_m=th,
            thickness_slope=clip("thickness_slope", rng.normal(0, 0.05)),
            thickness_undulation=u(0.0, 0.05),
            tilt_x=tilt,
            tilt_y=clip("tilt_y", rng.normal(0, 0.03)),
            curvature_m_inv=curv,
            undulation_amp_m=u(0.0, 15e-6),
            undulation_wavelength_m=u(0.8e-3, 3e-3),
            undulation_phase_rad=u(0, 2 * math.pi),
            puncture_depth_m=u(40e-6, 150e-6),
            dent_width_m=u(150e-6, 350e-6),
            hook_sharpness=u(0.2, 1.0),
            rpe_coupling=u(0.04, 0.2),
            rpe_width_factor=u(1.5, 2.8),
            bounce_fraction=bounce,
            bounce_tau_s=u(0.1, 0.5),
            relax_tau_s=u(1.0, 5.0),
            residual_fraction=resid,
            friction_drag=drag,
            min_thickness_frac=0.25,
            breathing_phase_rad=u(0, 2 * math.pi),
            heartbeat_phase_rad=u(0, 2 * math.pi),
            start_x_frac=u(0.3, 0.55),
            start_height_m=u(200e-6, 400e-6),
            needle_y_m=u(-45e-6, 45e-6),
        )

    def replace(self, **kw) -> "EyeParams":
        return replace(self, **kw)

    def as_dict(self) -> dict:
        return asdict(self)


PHASES = ("outside", "border", "inside")


@dataclass
class GroundTruth:
    """Exact state at one instant. Rows/A-scans are float scan coordinates; z in m (+ deeper)."""

    t_s: float
    tip_xyz_m: tuple[float, float, float]
    tip_slice: int  # nearest slice to the needle's y (clipped to the scan)
    tip_ascan: float
    tip_row: float
    ilm_z_m: float  # deformed ILM under the tip
    rpe_z_m: float  # deformed RPE under the tip
    ilm_row: float
    rpe_row: float
    thickness_m: float  # rpe_z - ilm_z under the tip
    rel_depth: float  # (tip_z - ilm_z) / (rpe_z - ilm_z): < 0 above the ILM, 0 at it, 1 at the RPE
    punctured: bool
    phase: str  # "outside" | "border" | "inside"
    indentation_m: float  # current ILM dent amplitude at its centre
    ilm_rest_z_m: float  # ILM under the tip without the needle (with eye motion)
    eye_motion_z_m: float  # whole-eye axial offset m(t)
    puncture_t_s: float | None  # time of puncture, None before

    def as_dict(self) -> dict:
        d = asdict(self)
        d["tip_xyz_m"] = list(self.tip_xyz_m)
        return d


@njit(cache=True, nogil=True)
def _dent_g(dx, dy, w, sharp):
    rho2 = (dx * dx + dy * dy) / (w * w)
    return (1.0 - sharp) * math.exp(-0.5 * rho2) + sharp * math.exp(-math.sqrt(rho2) * 1.4142135623730951)


@njit(cache=True, nogil=True)
def _fill_rows(xs, ys, ilm_rest, rpe_rest, m, amp, cx, cy, w, sharp, coup, wr, min_frac, inv_axial, ilm_out, rpe_out,
               s0, s1):
    ns, na = ilm_rest.shape
    for s in range(s0, s1):
        dy = ys[s] - cy
        for a in range(na):
            dx = xs[a] - cx
            i0 = ilm_rest[s, a] + m
            r0 = rpe_rest[s, a] + m
            di = 0.0
            dr = 0.0
            if amp > 0.0:
                di = amp * _dent_g(dx, dy, w, sharp)
                dr = amp * coup * _dent_g(dx, dy, w * wr, sharp)
            zi = i0 + di
            zr = r0 + dr
            lim = zr - min_frac * (r0 - i0)
            if zi > lim:
                zi = lim
            ilm_out[s, a] = zi * inv_axial
            rpe_out[s, a] = zr * inv_axial


class Tissue:
    """Stateful needle-tissue model of one eye over one scan geometry (see the module docstring)."""

    def __init__(self, params: EyeParams, geom: ScanGeometry, tip0_xyz_m=None, *, angle_deg: float = 45.0):
        if not isinstance(params, EyeParams):
            raise TypeError("params must be an EyeParams")
        params.validate()
        if not (10.0 <= angle_deg <= 80.0):
            raise ValueError(f"angle_deg={angle_deg} must be in [10, 80]")
        self.params = params
        self.geom = geom
        self.angle_rad = math.radians(angle_deg)
        sp = geom.spacing
        self._xs = np.arange(geom.n_ascans, dtype=np.float64) * sp.lateral_m
        self._ys = (np.arange(geom.n_slices, dtype=np.float64) - (geom.n_slices - 1) / 2.0) * sp.slice_m
        self._xc = 0.5 * (geom.n_ascans - 1) * sp.lateral_m
        X, Y = np.meshgrid(self._xs, self._ys)
        self._ilm_rest, self._rpe_rest = self.rest_z(X, Y)
        self._inv_axial = 1.0 / sp.axial_m
        if tip0_xyz_m is None:
            tip0_xyz_m = self._default_tip0()
        self.tip0_xyz_m = np.asarray(tip0_xyz_m, dtype=np.float64).reshape(3).copy()
        if not np.isfinite(self.tip0_xyz_m).all():
            raise ValueError(f"tip0_xyz_m={tip0_xyz_m!r} must be finite")
        self.reset()

    # ----- shape -----
    def rest_z(self, x, y):
        """Rest (undeformed, no eye motion) ILM and RPE depth in m at points x, y (m)."""
        p = self.params
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        dx = x - self._xc
        w = self.geom.n_ascans * self.geom.spacing.lateral_m
        ilm = (
            p.ilm_center_z_m
            + p.tilt_x * dx
            + p.tilt_y * y
            - 0.5 * p.curvature_m_inv * (dx * dx + y * y)
            + p.undulation_amp_m * np.sin(2 * np.pi * x / p.undulation_wavelength_m + p.undulation_phase_rad)
        )
        th = p.thickness_m * (
            1.0 + p.thickness_slope * dx / w
            + p.thickness_undulation * np.sin(2 * np.pi * x / (0.7 * w) + 1.3 * p.undulation_phase_rad + 0.5)
        )
        return ilm, ilm + th

    def travel_to_rel_depth(self, rel_depth: float) -> float:
        """Travel (m) along the needle axis from ``tip0_xyz_m`` at which the tip reaches ``rel_depth`` of the
        rest retina (0 ILM, 1 RPE); 5 mm if it never does."""
        u = np.array([math.cos(self.angle_rad), 0.0, math.sin(self.angle_rad)])
        s = np.linspace(0.0, 5e-3, 8193)
        p = self.tip0_xyz_m[:, None] + u[:, None] * s[None, :]
        i, r = self.rest_z(p[0], p[1])
        rel = (p[2] - i) / (r - i)
        k = int(np.argmax(rel >= rel_depth))
        if rel[k] < rel_depth:
            return 5e-3
        if k == 0:
            return 0.0
        f = (rel_depth - rel[k - 1]) / (rel[k] - rel[k - 1])
        return float(s[k - 1] + f * (s[k] - s[k - 1]))

    #: additive whole-eye axial offset in m (fault injection: a sudden eye jump, ``rt/daemon/faults.py``)
    jump_m = 0.0
    #: richer motion (``retinject.drivers.sim.eye_motion.EyeMotion``: varying breathing/heartbeat, drift, jumps) in place
    #: of the params' two sinusoids when set
    motion = None

    def eye_motion(self, t_s: float) -> float:
        """Whole-eye axial offset m(t) in m (breathing + heartbeat + injected ``jump_m``)."""
        if self.motion is not None:
            return self.motion.z(t_s) + self.jump_m
        p = self.params
        return p.breathing_amp_m * math.sin(2 * math.pi * p.breathing_hz * t_s + p.breathing_phase_rad) + (
            p.heartbeat_amp_m * math.sin(2 * math.pi * p.heartbeat_hz * t_s + p.heartbeat_phase_rad)
        ) + self.jump_m

    def _default_tip0(self) -> np.ndarray:
        """Start: ``start_height_m`` above the rest ILM, but at least ``MIN_START_ROW`` rows below the top of the
        scan, so that the needle is in view when the insertion starts (as a surgeon positions it); a tip at the
        top edge shows too little needle to be found (an eye with a high ILM and a large start height)."""
        p, g = self.params, self.geom
        x0 = p.start_x_frac * g.n_ascans * g.spacing.lateral_m
        ilm0 = float(self.rest_z(x0, p.needle_y_m)[0])
        z0 = max(ilm0 - p.start_height_m, MIN_START_ROW * g.spacing.axial_m)
        return np.array([x0, p.needle_y_m, z0])

    # ----- state -----
    def reset(self) -> None:
        """Back to rest: no dent, not punctured, time 0."""
        self.t_s = 0.0
        self.tip = self.tip0_xyz_m.copy()
        self.punctured = False
        self.puncture_t_s: float | None = None
        self._amp = 0.0  # current dent amplitude A (m)
        self._fast = 0.0  # fast (bounce-back) part of A after puncture
        self._slow = 0.0  # slow (relaxing) part
        self._res = 0.0  # residual
        self._hole_z = 0.0  # depth of the ILM hole in the tissue frame (m)
        self._cx = float(self.tip[0])
        self._cy = float(self.tip[1])
        self._m = self.eye_motion(0.0)
        self._started = False

    def advance(self, t_s: float, tip_xyz_m) -> None:
        """Step the deformation state to time ``t_s`` (s, never backwards) with the needle tip at ``tip_xyz_m``."""
        t_s = float(t_s)
        if self._started and t_s < self.t_s - 1e-12:
            raise ValueError(f"Tissue.advance: time went backwards ({t_s} < {self.t_s})")
        tip = np.asarray(tip_xyz_m, dtype=np.float64).reshape(3)
        if not np.isfinite(tip).all():
            raise ValueError(f"Tissue.advance: tip {tip_xyz_m!r} is not finite")
        dt = t_s - self.t_s if self._started else 0.0
        self._started = True
        self.t_s = t_s
        self.tip[:] = tip
        self._m = m = self.eye_motion(t_s)
        p = self.params
        if not self.punctured:
            self._cx, self._cy = float(tip[0]), float(tip[1])
            ilm_rest = float(self.rest_z(tip[0], tip[1])[0]) + m
            d = float(tip[2]) - ilm_rest
            if d >= p.puncture_depth_m:
                self.punctured = True
                self.puncture_t_s = t_s
                a0 = p.puncture_depth_m
                self._fast = p.bounce_fraction * a0
                self._res = p.residual_fraction * a0
                self._slow = max(a0 - self._fast - self._res, 0.0)
                self._hole_z = float(tip[2]) - m
                self._amp = a0
            else:
                self._amp = max(d, 0.0)
        else:
            if dt > 0.0:
                self._fast *= math.exp(-dt / p.bounce_tau_s)
                self._slow *= math.exp(-dt / p.relax_tau_s)
            # friction drags the ILM rim along the shaft as the needle goes deeper (the hook at the needle)
            drag = p.friction_drag * max(0.0, float(tip[2]) - m - self._hole_z)
            self._amp = self._fast + self._slow + min(self._res + drag, p.puncture_depth_m)

    # ----- surfaces -----
    def layer_rows(self, ilm_out: np.ndarray, rpe_out: np.ndarray, slice_index: int | None = None) -> None:
        """Fill (n_slices, n_ascans) float64 arrays with the deformed ILM and RPE rows (allocation-free);
        with ``slice_index`` only that slice's row of the arrays."""
        p = self.params
        s0, s1 = (0, self.geom.n_slices) if slice_index is None else (int(slice_index), int(slice_index) + 1)
        _fill_rows(self._xs, self._ys, self._ilm_rest, self._rpe_rest, self._m, self._amp, self._cx, self._cy,
                   p.dent_width_m, p.hook_sharpness, p.rpe_coupling, p.rpe_width_factor, p.min_thickness_frac,
                   self._inv_axial, ilm_out, rpe_out, s0, s1)

    def layer_z(self, x_m, y_m):
        """Deformed (ilm_z, rpe_z) in m at points (x_m, y_m) (scalars or arrays)."""
        p = self.params
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        i0, r0 = self.rest_z(x, y)
        i0 = i0 + self._m
        r0 = r0 + self._m
        dx, dy = x - self._cx, y - self._cy

        def g(w):
            rho2 = (dx * dx + dy * dy) / (w * w)
            return (1 - p.hook_sharpness) * np.exp(-0.5 * rho2) + p.hook_sharpness * np.exp(-np.sqrt(rho2) * math.sqrt(2))

        zi = i0 + self._amp * g(p.dent_width_m)
        zr = r0 + self._amp * p.rpe_coupling * g(p.dent_width_m * p.rpe_width_factor)
        zi = np.minimum(zi, zr - p.min_thickness_frac * (r0 - i0))
        if zi.ndim == 0:
            return float(zi), float(zr)
        return zi, zr

    @property
    def indentation_m(self) -> float:
        return self._amp

    def ground_truth(self) -> GroundTruth:
        """The exact state at the last ``advance`` (tip, layers under it, relative depth, phase)."""
        g, p = self.geom, self.params
        x, y, z = (float(v) for v in self.tip)
        zi, zr = self.layer_z(x, y)
        th = zr - zi
        rel = (z - zi) / th
        ilm_rest = float(self.rest_z(x, y)[0]) + self._m
        contact_margin = 10e-6
        if not self.punctured:
            phase = "border" if z >= ilm_rest - contact_margin else "outside"
        elif z < zi:
            phase = "outside"
        else:
            a_p = p.puncture_depth_m
            strong = self._amp > 0.5 * a_p
            phase = "border" if (rel < 0.1 or (strong and rel < 0.25)) else "inside"
        sl = int(np.clip(round(float(g.slice_of_y(y))), 0, g.n_slices - 1))
        ax = g.spacing.axial_m
        return GroundTruth(
            t_s=self.t_s,
            tip_xyz_m=(x, y, z),
            tip_slice=sl,
            tip_ascan=x / g.spacing.lateral_m,
            tip_row=z / ax,
            ilm_z_m=zi,
            rpe_z_m=zr,
            ilm_row=zi / ax,
            rpe_row=zr / ax,
            thickness_m=th,
            rel_depth=rel,
            punctured=self.punctured,
            phase=phase,
            indentation_m=self._amp,
            ilm_rest_z_m=ilm_rest,
            eye_motion_z_m=self._m,
            puncture_t_s=self.puncture_t_s,
        )
