"""Estimate sources for the lockstep harness (``protocols.Estimates``) that need no renderer.

``TruthEstimates``: the eye's ground truth sampled at each frame's acquisition mid-point, with noise, published
a latency later; optionally with the retina motion model (``retinject.rt.motion``) of the eye's true axial motion. The
renderer + perception source is ``retinject.experiments.lockstep.PerceptionEstimates``.
"""
from __future__ import annotations

import numpy as np

from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, F_TIP_ABOVE_ILM, empty_estimate, target_layer_z


class TruthEstimates:
    """Estimates from the tissue's ground truth: one frame per ``frame_period_s``, sampled at the
    acquisition mid-point, published after a latency drawn uniformly from ``latency_s`` (s), with Gaussian
    noise (std, m) on the tip, ILM and RPE depths; ``dropout`` is the probability that a frame is published
    invalid (no needle found). With ``motion_cfg`` (a Config) the records also carry the retina motion model
    (``retinject.rt.motion.MotionEstimator`` fed with the eye's true axial offset at the slice times already acquired
    when the frame is sampled, plus the ILM noise)."""

    def __init__(self, geom, target_p: float, frame_period_s: float = 0.115, latency_s=(0.020, 0.040),
                 noise_m=(3e-6, 4e-6, 6e-6), dropout: float = 0.0, seed: int = 0, motion_cfg=None) -> None:
        if not (frame_period_s > 0 and 0 <= latency_s[0] <= latency_s[1]):
            raise ValueError(f"bad frame period {frame_period_s!r} s or latency range {latency_s!r} s")
        self.geom = geom
        self.p = float(target_p)
        self.T_ns = int(round(frame_period_s * 1e9))
        self.latency = tuple(float(x) for x in latency_s)
        self.noise = tuple(float(x) for x in noise_m)
        self.dropout = float(dropout)
        self.seed = int(seed)
        self.enabled = True  # False: nothing is published any more (perception stalled; tests)
        self.tip_bias_m = 0.0  # added to the estimated tip depth (a wrong estimate; tests)
        self.drop_frames: set = set()  # frame numbers published invalid (tests)
        self.low_conf: dict = {}  # confidence field -> value published instead (tests: a low-confidence tip/layer)
        self.low_conf_frames: set | None = None  # frame numbers it applies to (None: every frame)
        self.motion_blind = False  # True: frames carry no motion measurement (the model coasts; tests)
        self._ilm = np.zeros((geom.n_slices, geom.n_ascans))
        self._rpe = np.zeros((geom.n_slices, geom.n_ascans))
        self.motion = None
        if motion_cfg is not None:
            from retinject.rt.motion import MotionEstimator

            self.motion = MotionEstimator(motion_cfg, geom)
            self._moff = np.full(geom.n_slices, np.nan)
        self.reset()

    def reset(self) -> None:
        if self.motion is not None:
            self.motion.reset()
        self.rng = np.random.default_rng(self.seed)
        self._mrng = np.random.default_rng([self.seed, 0x307])  # motion noise: the other draws stay as they were
        self.seq = 0
        self.next_acq_ns = self.T_ns // 2
        self.pending: list[tuple[int, np.ndarray]] = []  # (publish time, record)
        self.published = 0

    def poll(self, t_ns: int, tissue, est_rec) -> bool:
        if not self.enabled:
            return False
        if t_ns >= self.next_acq_ns:
            self.pending.append((self.next_acq_ns + int(self.rng.uniform(*self.latency) * 1e9), self._sample(tissue, self.next_acq_ns)))
            self.next_acq_ns += self.T_ns
        if self.pending and t_ns >= self.pending[0][0]:
            t_pub, rec = self.pending.pop(0)
            rec["t_pub_ns"] = t_ns
            est_rec[()] = rec
            self.published += 1
            return True
        return False

    def _sample(self, tissue, t_acq_ns: int) -> np.ndarray:
        gt = tissue.ground_truth()
        r = empty_estimate()
        self.seq += 1
        r["frame_seq"] = self.seq
        r["t_acq_ns"] = t_acq_ns
        mo = self.motion
        if mo is not None and hasattr(tissue, "eye_motion"):
            ns = self.geom.n_slices
            dts = mo.acq_s / ns
            for s in range(ns):
                ts = t_acq_ns + int(round((s - 0.5 * (ns - 1)) * dts * 1e9))
                ok = ts <= t_acq_ns and not self.motion_blind
                self._moff[s] = (tissue.eye_motion(ts * 1e-9) + self._mrng.normal(0, self.noise[1])) if ok else np.nan
            mo.ingest(self._moff, t_acq_ns, r)
        if (self.dropout and self.rng.random() < self.dropout) or self.seq in self.drop_frames:
            r["flags"] = 0
            r["confidence"] = 0.0
            return r
        n_tip, n_ilm, n_rpe = self.noise
        tip = gt.tip_xyz_m[2] + self.rng.normal(0, n_tip) + self.tip_bias_m
        ilm = gt.ilm_z_m + self.rng.normal(0, n_ilm)
        rpe = gt.rpe_z_m + self.rng.normal(0, n_rpe)
        th = rpe - ilm
        ax = self.geom.spacing.axial_m
        tissue.layer_rows(self._ilm, self._rpe)
        med = float(np.median(self._ilm)) * ax
        rel = (tip - ilm) / th
        flags = F_NEEDLE_FOUND | F_LAYERS_FOUND | (F_TIP_ABOVE_ILM if rel < 0 else 0)
        tgt = target_layer_z(ilm, th, self.p)
        r["flags"] = flags
        r["tip_slice"] = gt.tip_slice
        r["tip_ascan"] = gt.tip_ascan
        r["tip_row"] = tip / ax
        r["ilm_row"] = ilm / ax
        r["rpe_row"] = rpe / ax
        r["tip_z_m"] = tip
        r["ilm_z_m"] = ilm
        r["rpe_z_m"] = rpe
        r["thickness_m"] = th
        r["rel_depth"] = rel
        r["target_p"] = self.p
        r["target_z_m"] = tgt
        r["dist_m"] = tgt - tip
        r["ilm_median_z_m"] = med
        r["ilm_conf_m"] = 0.0
        r["rpe_conf_m"] = 0.0
        r["confidence"] = 0.95
        r["tip_conf"] = r["ilm_conf"] = r["rpe_conf"] = 0.983  # (their product is the overall 0.95)
        if self.low_conf and (self.low_conf_frames is None or self.seq in self.low_conf_frames):
            for k, v in self.low_conf.items():
                r[k] = v
        return r
