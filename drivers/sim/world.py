"""The simulated world: one eye (``Tissue``), the OCT renderer and the scanner's acquisition timing.

API (stable)::

    w = SimWorld(cfg, seed=None)           # cfg: a configuration (read only: its sim, robot and scan keys)
    w.geom, w.tissue, w.renderer, w.params, w.frame_period_ns, w.tip0_xyz_m
    f = w.acquire(t_start_ns, tip_of_t, img_out=None, lab_out=None, labels=True)   # -> SimFrame
    img, lab, gt = random_scene(geom, rng, renderer)   # one random training frame (random eye, pose, look)
    w.last_layer_rows                      # (ilm_rows, rpe_rows) rendered in the last acquire (views)
    w.reset()                              # tissue back to rest, frame counter to 0

``tip_of_t(t_ns) -> (3,) xyz m`` gives the needle tip during the acquisition. A B5-scan takes one frame
period; slice ``s`` is sampled at ``t_start + (s + 0.5) * period / n_slices`` (the tissue is advanced to that
time with the needle there, then that slice's layers and needle are taken), so motion during the acquisition
shows up as it does on a real scanner. The frame is time-stamped at mid-acquisition
``t_acq_ns = t_start_ns + period // 2``, and its ground truth is the state at that instant.
Consecutive acquisitions must not go back in time (the tissue is stateful).

Motion: ``w.motion`` (``retinject.drivers.sim.eye_motion.EyeMotion`` or None) when ``sim.randomize_motion`` or the
varying-motion keys are set; the tissue (and any evaluation tissue: ``tissue.motion = w.motion``) uses it.

Eye: ``cfg.sim.randomize_eye`` false -> ``EyeParams.default()``, true -> ``EyeParams.sample`` from the seed;
``cfg.sim`` motion amplitudes/frequencies and ``bounce_back`` are applied on top. Seed: ``seed`` argument,
else ``cfg.sim.seed``; the same seed and the same calls give identical frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinject.drivers.sim.oct_render import OctRenderer
from retinject.drivers.sim.tissue import EyeParams, GroundTruth, Tissue


@dataclass
class SimFrame:
    """One acquired B5-scan. ``labels`` is None when not rendered; ``tips_xyz_m`` per slice (m)."""

    image: np.ndarray  # uint8 (n_slices, n_rows, n_ascans)
    labels: np.ndarray | None  # uint8, same shape; 0 bg, 1 needle, 2 ILM, 3 RPE
    t_acq_ns: int  # mid-acquisition time stamp
    t_start_ns: int
    frame_seq: int
    truth: GroundTruth  # state at t_acq_ns
    tips_xyz_m: np.ndarray  # (n_slices, 3) tip while each slice was acquired


class SimWorld:
    """Tissue + renderer + acquisition timing (see the module docstring)."""

    def __init__(self, cfg, seed: int | None = None, *, params: EyeParams | None = None):
        if cfg is None:  # drivers do not import the configuration module (layer rule): the caller loads it
            raise TypeError("SimWorld needs a configuration (e.g. retinject.config.load_config())")
        self.cfg = cfg
        sim = cfg.sim
        self.seed = int(sim.seed if seed is None else seed)
        if not (0 <= self.seed < 2**63):
            raise ValueError(f"seed={seed!r} must be a non-negative integer")
        self.geom = cfg.scan_geometry()
        rng = np.random.default_rng([self.seed, 0xE7E])
        if params is None:
            params = EyeParams.sample(rng) if sim.randomize_eye else EyeParams.default()
        params = params.replace(
            breathing_amp_m=sim.breathing_amp, breathing_hz=sim.breathing_hz,
            heartbeat_amp_m=sim.heartbeat_amp, heartbeat_hz=sim.heartbeat_hz,
        )
        if not sim.bounce_back:
            params = params.replace(bounce_fraction=0.0)
        self.params = params
        angle = cfg.robot.insertion_angle_deg
        self.tissue = Tissue(params, self.geom, angle_deg=angle)
        self.motion = make_motion(sim, params, rng)
        self.tissue.motion = self.motion
        self.renderer = OctRenderer(self.geom, seed=self.seed, needle_radius_m=0.5 * sim.needle_diameter,
                                    angle_deg=angle, label_band_rows=sim.label_band_rows, label_layers=sim.label_layers,
                                    randomize=sim.randomize_appearance)
        self.frame_period_ns = int(round(sim.frame_period * 1e9))
        ns = self.geom.n_slices
        self._ilm = np.empty((ns, self.geom.n_ascans), np.float64)
        self._rpe = np.empty((ns, self.geom.n_ascans), np.float64)
        self._tips = np.empty((ns, 3), np.float64)
        self._img = np.empty(self.geom.shape, np.uint8)
        self._lab = np.empty(self.geom.shape, np.uint8)
        self.frame_seq = 0
        self._last_t_ns: int | None = None
        self._check_depth_range()

    def _check_depth_range(self) -> None:
        """The scan's depth range must hold the simulated retina (else every frame is blank tissue-wise, and a
        recording or a run would look normal without a single layer): the ILM and RPE of the rest retina at the
        scan's centre lie inside 0 .. n_rows. Raises ``ValueError`` (a configuration problem) otherwise."""
        from retinject.vocab.scan import ScanError

        self.tissue.layer_rows(self._ilm, self._rpe)
        g = self.geom
        mid = g.n_slices // 2
        ilm = float(np.median(self._ilm[mid]))
        rpe = float(np.median(self._rpe[mid]))
        if not (ilm >= 0.0 and rpe < g.n_rows):
            ax_um = g.spacing.axial_m * 1e6
            raise ScanError(f"the scan's depth range ({g.n_rows} rows x {ax_um:.3g} um = {g.n_rows * ax_um / 1e3:.3g} mm) "
                            f"does not contain the simulated retina (ILM at {ilm * ax_um / 1e3:.3g} mm, RPE at "
                            f"{rpe * ax_um / 1e3:.3g} mm below the top): raise scan.n_rows or scan.axial_um")

    @property
    def tip0_xyz_m(self) -> np.ndarray:
        """Initial needle tip (m), above the ILM, shaft entering from the top edge."""
        return self.tissue.tip0_xyz_m.copy()

    @property
    def last_layer_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(ilm_rows, rpe_rows) (n_slices, n_ascans) float rows as sampled slice by slice during the last
        ``acquire`` (what was rendered; views, overwritten by the next call)."""
        return self._ilm, self._rpe

    def reset(self) -> None:
        self.tissue.reset()
        self.frame_seq = 0
        self._last_t_ns = None

    def slice_times_ns(self, t_start_ns: int) -> np.ndarray:
        """Sampling instant of each slice (ns)."""
        ns = self.geom.n_slices
        return t_start_ns + ((np.arange(ns) + 0.5) * self.frame_period_ns / ns).astype(np.int64)

    def acquire(self, t_start_ns: int, tip_of_t, img_out: np.ndarray | None = None, lab_out: np.ndarray | None = None,
                labels: bool = True) -> SimFrame:
        """Acquire one B5-scan starting at ``t_start_ns``; ``tip_of_t(t_ns)`` -> tip xyz (m).

        Returns a ``SimFrame``. Without ``img_out``/``lab_out`` the world's own buffers are used (overwritten
        by the next call: copy what you keep)."""
        t_start_ns = int(t_start_ns)
        if self._last_t_ns is not None and t_start_ns < self._last_t_ns:
            raise ValueError(f"SimWorld.acquire: t_start_ns={t_start_ns} is before the previous acquisition's end")
        ns = self.geom.n_slices
        t_mid = t_start_ns + self.frame_period_ns // 2
        times = self.slice_times_ns(t_start_ns)
        truth = None
        for s in range(ns):
            ts = int(times[s])
            if truth is None and ts > t_mid:
                self.tissue.advance(t_mid * 1e-9, tip_of_t(t_mid))
                truth = self.tissue.ground_truth()
            tip = np.asarray(tip_of_t(ts), dtype=np.float64)
            if tip.shape != (3,) or not np.isfinite(tip).all():
                raise ValueError(f"SimWorld.acquire: tip_of_t({ts}) must give 3 finite coordinates (m), got {tip!r}")
            self._tips[s] = tip
            self.tissue.advance(ts * 1e-9, tip)
            self.tissue.layer_rows(self._ilm, self._rpe, slice_index=s)
            if ts == t_mid:
                truth = self.tissue.ground_truth()
        if truth is None:
            self.tissue.advance(t_mid * 1e-9, tip_of_t(t_mid))
            truth = self.tissue.ground_truth()
        img = self._img if img_out is None else img_out
        lab = (self._lab if lab_out is None else lab_out) if labels else None
        self.renderer.render_layers(self._ilm, self._rpe, self._tips, img, lab)
        self._last_t_ns = t_start_ns + self.frame_period_ns
        seq = self.frame_seq
        self.frame_seq += 1
        return SimFrame(img, lab, t_mid, t_start_ns, seq, truth, self._tips.copy())


def make_motion(sim, params: EyeParams, rng: np.random.Generator):
    """The eye's ``EyeMotion`` from ``cfg.sim`` (None: the params' plain sinusoids, as before). Drawn per eye
    with ``sim.randomize_motion`` (from ``rng``, after the eye's parameters)."""
    from retinject.drivers.sim.eye_motion import EyeMotion, MotionParams

    base = MotionParams(breathing_amp_m=params.breathing_amp_m, breathing_hz=params.breathing_hz,
                        breathing_phase_rad=params.breathing_phase_rad, heartbeat_amp_m=params.heartbeat_amp_m,
                        heartbeat_hz=params.heartbeat_hz, heartbeat_phase_rad=params.heartbeat_phase_rad,
                        freq_var=sim.motion_freq_var, amp_var=sim.motion_amp_var, drift_m_s=sim.drift,
                        jump_rate_hz=sim.jump_rate_hz, jump_amp_m=sim.jump, seed=int(rng.integers(2**31)))
    if sim.randomize_motion:
        return EyeMotion(MotionParams.sample(rng, base))
    if base.freq_var or base.amp_var or base.drift_m_s or (base.jump_rate_hz and base.jump_amp_m):
        return EyeMotion(base)
    return None


def random_scene(geom, rng: np.random.Generator, renderer: OctRenderer, img_out=None, lab_out=None, *,
                 angle_deg: float = 45.0, speed_m_s: float = 0.3e-3, max_rel_depth: float = 0.98):
    """One random training frame: a random eye (``EyeParams.sample``), the needle advanced at ``speed_m_s``
    from its start to a random point between 60 um before the rest ILM and ``max_rel_depth`` (so that
    outside, denting, just punctured / bouncing back and inside states all occur), rendered with
    ``renderer`` (build it with ``randomize=True`` for domain randomisation). Returns
    (img, lab, GroundTruth). Deterministic in ``rng``. ~1 ms plus the render."""
    tissue = Tissue(EyeParams.sample(rng), geom, angle_deg=angle_deg)
    a = tissue.angle_rad
    u = np.array([np.cos(a), 0.0, np.sin(a)])
    s_ilm = tissue.travel_to_rel_depth(0.0)
    s_end = tissue.travel_to_rel_depth(max_rel_depth)
    s = float(rng.uniform(max(s_ilm - 60e-6 / np.sin(a), 0.0), s_end))
    dt = 0.02
    t_end = s / speed_m_s
    n = int(t_end / dt) + 1
    tip0 = tissue.tip0_xyz_m
    # start just above the ILM (the far-away part of the approach changes nothing), step to the end
    t_first = max(0.0, (s_ilm - 20e-6) / speed_m_s)
    for k in range(n + 1):
        ts = min(t_first + k * dt, t_end)
        tissue.advance(ts, tip0 + u * speed_m_s * ts)
        if ts >= t_end:
            break
    img, lab = renderer.render(tissue, tip0 + u * s, img_out, lab_out, frame_seed=int(rng.integers(2**63)))
    return img, lab, tissue.ground_truth()
