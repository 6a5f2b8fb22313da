"""Synthetic labelled B5-scans with exact ground truth, for warm-up, kernel tests and property tests.

Not the simulator (``drivers/sim``): a deliberately simple geometric scene - tilted, curved ILM and RPE
surfaces (optionally dented near the needle), a 45 deg cylindrical needle whose top surface is seen in the
slices its cross-section reaches, its shadow hiding the layers below it, label bands of a few rows, and a
plain intensity image (dark vitreous, grey retina, bright RPE and needle, dark shadow, multiplicative
speckle). Rows/A-scans are full-resolution scan units; truth surfaces are continuous rows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rt.scan import ScanGeometry


@dataclass
class SynthCase:
    labels: np.ndarray  # uint8 (S, R, A)
    image: np.ndarray  # uint8 (S, R, A)
    ilm: np.ndarray  # (S, A) true ILM row
    rpe: np.ndarray  # (S, A) true RPE row
    shadow: np.ndarray  # bool (S, A): needle present in that A-scan (layers below it hidden)
    needle_top: np.ndarray  # (S, A) top-surface row, NaN where no needle
    tip_slice: int  # slice nearest the needle centre (-1: no needle)
    tip_ascan: float
    tip_row: float


def synth_case(
    geom: ScanGeometry = ScanGeometry(),
    seed: int = 0,
    *,
    needle: bool = True,
    depth_rows: float = 60.0,
    tip_ascan: float | None = None,
    flip: bool = False,
    centre_slice_offset: float = 0.0,
    radius_um: float = 100.0,
    angle_deg: float = 45.0,
    band: int = 3,
    ilm_visible_under_shaft: float = 0.0,
    dent_rows: float = 20.0,
    noise: float = 0.25,
) -> SynthCase:
    """One scene. ``depth_rows``: tip depth below the (undented) ILM along the tip A-scan, < 0 above it.

    ``centre_slice_offset``: needle axis y offset in slices from the middle slice. ``flip``: the needle
    enters from the right (mirror image). Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    ns, nr, na = geom.shape
    sp = geom.spacing
    a = np.arange(na, dtype=float)
    s_idx = np.arange(ns, dtype=float)
    # layers (rows): base + tilt + curvature + a small change across slices
    base = nr * rng.uniform(0.15, 0.25)
    tilt = rng.uniform(-0.1, 0.1) * nr / na
    curv = rng.uniform(-1.0, 1.0) * 0.1 * nr / (na * na)
    ytilt = rng.uniform(-0.5, 0.5)
    ilm0 = base + tilt * (a - na / 2) + curv * (a - na / 2) ** 2
    ilm = ilm0[None, :] + ytilt * (s_idx[:, None] - (ns - 1) / 2)
    thick = nr * rng.uniform(0.13, 0.16) * (1.0 + 0.05 * np.sin(2 * np.pi * a / na * rng.uniform(0.5, 2.0)))[None, :]
    rpe = ilm + thick
    ilm = ilm.copy()
    shadow = np.zeros((ns, na), bool)
    top = np.full((ns, na), np.nan)
    t_slice, t_a, t_r = -1, np.nan, np.nan
    if needle:
        ang = np.deg2rad(angle_deg)
        ta = tip_ascan if tip_ascan is not None else na * rng.uniform(0.5, 0.65)
        ti = int(np.clip(round(ta), 0, na - 1))
        # depth of the axis tip so that the top surface of the centre slice ends depth_rows below the ILM
        r_rows = radius_um * 1e-6 / sp.axial_m
        tr_top = ilm0[ti] + depth_rows
        slope = np.tan(ang) * sp.lateral_m / sp.axial_m  # rows per A-scan
        yc = (ns - 1) / 2 + centre_slice_offset
        if dent_rows > 0 and depth_rows > -5:
            # the ILM is pushed down around the entry point
            x_entry = ta - (tr_top - ilm0[ti]) / slope
            dent = dent_rows * np.exp(-0.5 * ((a - x_entry) / (0.04 * na)) ** 2)
            ilm = ilm + dent[None, :]
        for s in range(ns):
            dy_m = (s - yc) * sp.slice_m
            if abs(dy_m) >= radius_um * 1e-6:
                continue
            drop = (r_rows - np.sqrt(max(r_rows**2 - (dy_m / sp.axial_m) ** 2, 0.0))) / np.cos(ang)  # off-centre: lower
            end = ta - 0.2 * drop  # and ends a little earlier
            cols = a <= end
            z = tr_top + drop + slope * (a - ta)
            ok = cols & (z >= 0) & (z < nr - band)
            top[s, ok] = z[ok]
            shadow[s, ok] = True
        t_slice = int(np.argmin(np.abs(s_idx - yc))) if np.isfinite(top).any() else -1
        if t_slice >= 0:
            okc = np.flatnonzero(np.isfinite(top[t_slice]))
            if okc.size:
                last = okc[-1]
                t_a = float(last)
                t_r = float(top[t_slice, last])
            else:
                t_slice = -1
    rpe = np.maximum(rpe, ilm + 10)
    if flip:
        ilm, rpe, shadow, top = ilm[:, ::-1].copy(), rpe[:, ::-1].copy(), shadow[:, ::-1].copy(), top[:, ::-1].copy()
        if t_slice >= 0:
            t_a = na - 1 - t_a
    labels = np.zeros(geom.shape, np.uint8)
    img = np.full(geom.shape, 12.0)
    rows = np.arange(nr)[:, None]
    for s in range(ns):
        il = np.round(ilm[s]).astype(int)
        rp = np.round(rpe[s]).astype(int)
        tp = np.where(np.isfinite(top[s]), np.round(np.nan_to_num(top[s], nan=-1e6)), -10**6).astype(int)
        retina = (rows >= il[None, :]) & (rows < rp[None, :])
        img[s][retina] = 90.0
        rpe_band = (rows >= rp[None, :]) & (rows < rp[None, :] + 12)
        img[s][rpe_band] = 200.0
        ilm_band = (rows >= il[None, :]) & (rows < il[None, :] + 4)
        img[s][ilm_band] = 150.0
        needle_body = shadow[s][None, :] & (rows >= tp[None, :])
        img[s][needle_body] = 6.0
        needle_band = shadow[s][None, :] & (rows >= tp[None, :]) & (rows < tp[None, :] + 5)
        img[s][needle_band] = 250.0
        for c in range(na):
            if shadow[s, c]:
                labels[s, tp[c] : tp[c] + band, c] = 1
                if il[c] < tp[c] or rng.random() < ilm_visible_under_shaft:
                    labels[s, il[c] : min(il[c] + band, tp[c]) if il[c] < tp[c] else il[c] + band, c] = 2
            else:
                labels[s, il[c] : il[c] + band, c] = 2
                labels[s, rp[c] : rp[c] + band, c] = 3
    img *= rng.gamma(1.0 / noise**2, noise**2, size=img.shape) if noise > 0 else 1.0
    image = np.clip(img, 0, 255).astype(np.uint8)
    return SynthCase(labels, image, ilm, rpe, shadow, top, t_slice, t_a, t_r)


def pool_labels(labels: np.ndarray, pr: int, pc: int) -> np.ndarray:
    """Coarse labels the way the segmenter is trained (tools/train/data.coarse_labels): a (pr x pc) block
    takes the highest-priority class present in it, needle > ILM > RPE > background."""
    ns, nr, na = labels.shape
    hv, wv = nr // pr, na // pc
    b = labels[:, : hv * pr, : wv * pc].reshape(ns, hv, pr, wv, pc)
    rank = np.array([0, 3, 2, 1], np.uint8)[np.minimum(b, 3)]
    best = rank.max(axis=(2, 4))
    return np.array([0, 3, 2, 1], np.uint8)[best]
