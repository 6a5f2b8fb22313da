"""Training data for the segmenter from the simulated OCT, with domain randomisation.

Each sample frame is one B5-scan rendered by ``retinject.drivers.sim.oct_render.OctRenderer`` (appearance randomised
per frame: gain, display range, contrast, speckle, noise floor, blur, needle brightness, shadow) of a random
eye (``EyeParams.sample``) with the needle in one of four poses:

* ``none``     — no needle in the scan (empty frame),
* ``above``    — tip 5 .. 600 um above the rest ILM (no contact),
* ``pressing`` — tip below the rest ILM by 0 .. 98 % of the puncture depth (the ILM dented, not punctured),
* ``inside``   — punctured, tip at relative depth 0.02 .. 0.95 between ILM and RPE, 0.01 .. 5 s after the
  puncture (so the dent is anywhere between just-recoiling and relaxed); the puncture is where the needle's
  axis through the final tip crosses the dented ILM, so the ILM's hook sits on the shaft,
* ``deep``     — as ``inside`` at relative depth 0.7 .. 0.98 (the shapes of deep real insertions: the ILM
  hooked onto the shaft 30-60 A-scans behind the tip, the RPE visible under the needle's end),
* ``trajectory`` — ``retinject.drivers.sim.world.random_scene``: the needle driven along its axis at 0.3 mm/s from its
  start to a random point between 60 um above the ILM and relative depth 0.98 (physically consistent dent,
  puncture, bounce-back and shaft friction).

The tip's lateral position is uniform over 15 .. 85 % of the B-scan width and its slice offset within
+/- 60 um (the needle radius is 55 um), so the needle is missing in some slices.

Frames are reduced at once to what the network sees, with the same kernel as inference
(``retinject.rt.segmenter.pool_s2d``, normalisation applied later): ``x`` (n, k*k, Gh, Gw) float16 pooled intensities
in [0, 1] (0 in the padding), and coarse labels ``y`` (n, Gh*k, Gw*k) uint8 from ``coarse_labels``.

Coarse labels keep thin bands: a coarse pixel (pool_r x pool_c full-resolution pixels) takes the class of
any labelled pixel inside it with priority needle > ILM > RPE > background, so the first coarse row of a
class along an A-scan is ``floor(first full-resolution row / pool_r)``; the surface's first occurrence is
preserved (the renderer's 4-row bands cover 1 .. 2 coarse rows).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from retinject.vocab.scan import LABEL_ILM, LABEL_NEEDLE, LABEL_RPE, ScanGeometry
from retinject.rt.segmenter import pool_s2d

KINDS = ("none", "above", "pressing", "inside", "deep", "trajectory")
KIND_P = (0.10, 0.15, 0.13, 0.14, 0.10, 0.38)


@nb.njit(cache=True, nogil=True)
def coarse_labels(lab, pr, pc, out):
    """``lab`` (S, R, A) uint8 full-resolution labels -> ``out`` (S, >= R//pr, >= A//pc) coarse labels.

    Priority needle (1) > ILM (2) > RPE (3) > background; coarse pixels beyond R//pr, A//pc stay 0."""
    S, R, A = lab.shape
    Hv = R // pr
    Wv = A // pc
    out[...] = 0
    rank = np.array([0, 3, 2, 1], np.uint8)  # priority of class c
    for s in range(S):
        for h in range(Hv):
            for w in range(Wv):
                best = 0
                for r in range(h * pr, h * pr + pr):
                    for c in range(w * pc, w * pc + pc):
                        v = lab[s, r, c]
                        if rank[v] > rank[best]:
                            best = v
                out[s, h, w] = best
    return out


@dataclass
class FrameTruth:
    """Ground truth of one simulated frame (rows/A-scans at full resolution)."""

    kind: str
    phase: str  # outside | border | inside | none
    tip_slice: int
    tip_ascan: float
    tip_row: float
    ilm_row: float
    rpe_row: float
    needle_visible: bool  # any needle label in the volume


def _place_needle(rng, tissue, kind: str, geom: ScanGeometry) -> np.ndarray:
    """Drive ``tissue`` into the pose ``kind``; returns the tip (3,) m."""
    sp = geom.spacing
    width = geom.n_ascans * sp.lateral_m
    x = rng.uniform(0.15, 0.85) * width
    y = rng.uniform(-60e-6, 60e-6)
    p = tissue.params
    ilm = float(tissue.rest_z(x, y)[0]) + tissue.eye_motion(0.0)
    if kind == "none":
        tip = np.array([-3e-3, 0.0, 0.0])  # left of the scan: the shaft runs up-left, never into the image
        tissue.advance(0.0, tip)
        return tip
    if kind == "above":
        z = max(ilm - rng.uniform(5e-6, 600e-6), 0.0)
        tip = np.array([x, y, z])
        tissue.advance(0.0, tip)
        return tip
    if kind == "pressing":
        tip = np.array([x, y, ilm + rng.uniform(0.0, 0.98) * p.puncture_depth_m])
        tissue.advance(0.0, tip)
        return tip
    # inside / deep: puncture where the axis through the final tip crosses the ILM, wait, then advance along
    # the axis to the final tip (the ILM's hook stays where the needle entered)
    rel = rng.uniform(0.7, 0.98) if kind == "deep" else rng.uniform(0.02, 0.95)
    ca, sa = math.cos(tissue.angle_rad), math.sin(tissue.angle_rad)
    i0, r0 = (float(v) for v in tissue.rest_z(x, y))
    z_end = i0 + rel * (r0 - i0)  # first guess (rest layers); refined below on the dented layers
    d = 0.0
    for _ in range(4):  # hole on the axis at depth (rest ILM + puncture depth): fixed point in the travel d
        xh = x - d * ca
        zh = float(tissue.rest_z(xh, y)[0]) + tissue.eye_motion(0.0) + 1.01 * p.puncture_depth_m
        d = max((z_end - zh) / sa, 0.0)
    hole = np.array([x - d * ca, y, z_end - d * sa])
    tissue.advance(0.0, hole)
    t = rng.uniform(0.01, 5.0)
    tissue.advance(t, hole)
    zi, zr = tissue.layer_z(x, y)
    z = zi + rel * (zr - zi)
    tip = hole + np.array([ca, 0.0, sa]) * max((z - hole[2]) / sa, 0.0)
    tissue.advance(t + 1e-3, tip)
    return tip


class SimFrames:
    """Random simulated B5-scans with labels and ground truth (deterministic for a seed)."""

    def __init__(self, geom: ScanGeometry, seed: int, *, kinds=KINDS, kind_p=KIND_P):
        from retinject.drivers.sim.oct_render import OctRenderer

        self.geom = geom
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0x5E6])
        self.renderer = OctRenderer(geom, seed=self.seed, randomize=True)
        self.kinds = tuple(kinds)
        self.kind_p = np.asarray(kind_p, float) / np.sum(kind_p)
        self.img = np.empty(geom.shape, np.uint8)
        self.lab = np.empty(geom.shape, np.uint8)

    def next(self, kind: str | None = None) -> tuple[np.ndarray, np.ndarray, FrameTruth]:
        """Render one frame into the reused buffers ``img``, ``lab``; returns (img, lab, truth)."""
        from retinject.drivers.sim.tissue import EyeParams, Tissue

        rng = self.rng
        kind = self.kinds[rng.choice(len(self.kinds), p=self.kind_p)] if kind is None else kind
        if kind == "trajectory":
            from retinject.drivers.sim.world import random_scene

            _, _, gt = random_scene(self.geom, rng, self.renderer, self.img, self.lab)
            vis = bool((self.lab == LABEL_NEEDLE).any())
            return self.img, self.lab, FrameTruth(kind, gt.phase, int(gt.tip_slice), float(gt.tip_ascan),
                                                  float(gt.tip_row), float(gt.ilm_row), float(gt.rpe_row), vis)
        params = EyeParams.sample(rng)
        tissue = Tissue(params, self.geom)
        tip = _place_needle(rng, tissue, kind, self.geom)
        self.renderer.render(tissue, tip, self.img, self.lab, frame_seed=int(rng.integers(2**62)))
        gt = tissue.ground_truth()
        vis = bool((self.lab == LABEL_NEEDLE).any())
        phase = "none" if kind == "none" else gt.phase
        truth = FrameTruth(kind, phase, int(gt.tip_slice), float(gt.tip_ascan), float(gt.tip_row),
                           float(gt.ilm_row), float(gt.rpe_row), vis)
        return self.img, self.lab, truth


def reduce_frame(img: np.ndarray, lab: np.ndarray | None, pool, k: int, grid, x_out: np.ndarray, y_out: np.ndarray | None,
                 rowsum: np.ndarray | None = None, stats: np.ndarray | None = None) -> None:
    """One B5-scan (or any (S, R, A) stack) -> network view: ``x_out`` (S, k*k, Gh, Gw) pooled [0, 1],
    ``y_out`` (S, Gh*k, Gw*k) coarse labels. Same kernel as inference (normalisation left to the trainer)."""
    pr, pc = pool
    rowsum = np.zeros(img.shape[2], np.float32) if rowsum is None else rowsum
    stats = np.zeros(4, np.float64) if stats is None else stats
    tmp = x_out if x_out.dtype == np.float32 else np.empty(x_out.shape, np.float32)
    scale = 1.0 / 255.0 if img.dtype == np.uint8 else 1.0
    pool_s2d(img, img.dtype == np.uint8, pr, pc, k, scale, 0.0, 0.0, tmp, rowsum, stats)
    if tmp is not x_out:
        x_out[...] = tmp
    if lab is not None and y_out is not None:
        coarse_labels(lab, pr, pc, y_out)


def grid_for(geom: ScanGeometry, pool, k: int) -> tuple[int, int]:
    """Core grid (Gh, Gw): pooled size rounded up to a multiple of 8 * k (three stride-2 levels)."""
    m = 8 * k
    hv, wv = geom.n_rows // pool[0], geom.n_ascans // pool[1]
    return (int(math.ceil(hv / m) * m) // k, int(math.ceil(wv / m) * m) // k)


def make_sim_set(geom: ScanGeometry, n_frames: int, seed: int, pool=(4, 4), k: int = 4, progress: bool = False):
    """``n_frames`` simulated B5-scans reduced to the network view.

    Returns dict: ``x`` (n*S, k*k, Gh, Gw) float16, ``y`` (n*S, Gh*k, Gw*k) uint8, ``truth`` (list of
    FrameTruth, one per frame), ``lab_full`` None (full-resolution labels are not kept)."""
    gh, gw = grid_for(geom, pool, k)
    S = geom.n_slices
    x = np.zeros((n_frames * S, k * k, gh, gw), np.float16)
    y = np.zeros((n_frames * S, gh * k, gw * k), np.uint8)
    xs = np.zeros((S, k * k, gh, gw), np.float32)
    truths = []
    src = SimFrames(geom, seed)
    it = range(n_frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"simulate (seed {seed})", unit="frame", leave=False)
    rowsum = np.zeros(geom.n_ascans, np.float32)
    stats = np.zeros(4)
    for i in it:
        img, lab, truth = src.next()
        reduce_frame(img, lab, pool, k, (gh, gw), xs, y[i * S:(i + 1) * S], rowsum, stats)
        x[i * S:(i + 1) * S] = xs
        truths.append(truth)
    return {"x": x, "y": y, "truth": truths, "pool": tuple(pool), "k": k, "grid": (gh, gw), "seed": seed}


def class_counts(y: np.ndarray, n_classes: int = 4) -> np.ndarray:
    return np.bincount(y.ravel(), minlength=n_classes)[:n_classes]


__all__ = ["KINDS", "SimFrames", "FrameTruth", "coarse_labels", "reduce_frame", "make_sim_set", "grid_for",
           "class_counts", "LABEL_ILM", "LABEL_RPE", "LABEL_NEEDLE"]
