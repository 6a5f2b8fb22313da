"""What the view draws, computed from the daemon's records: layer lines, the virtual target layer, the tip,
the 3D scene's points, the depth sample of one estimate. Pure functions (numpy), no I/O.

Coordinates: label pixels -> full-resolution scan rows / A-scans (``row_scale``, ``col_scale``: full-resolution
rows / A-scans per label pixel, at the pixel's centre) -> the shown image (decimated by ``step``) or scan
coordinates in metres (``retinject.vocab.scan``: x = A-scan * lateral, y = (slice - mid) * slice spacing,
z = row * axial, +z deeper).
"""
from __future__ import annotations

import io
import math

import numpy as np

from retinject.vocab.estimate import F_BAD_INPUT, F_LAYERS_FOUND, F_NEEDLE_FOUND
from retinject.vocab.scan import ScanGeometry

NEEDLE, ILM, RPE = 1, 2, 3
LAYERS = {"needle": NEEDLE, "ilm": ILM, "rpe": RPE}
MAX_POINTS = 250  # per line and slice: enough for a 1000-A-scan B-scan on screen


def first_rows(lab2d: np.ndarray, cls: int) -> np.ndarray:
    """Label row of the first pixel of class ``cls`` down every label column (NaN where there is none)."""
    m = lab2d == cls
    r = m.argmax(axis=0).astype(np.float64)
    r[~m.any(axis=0)] = np.nan
    return r


def layer_rows(lab2d: np.ndarray, row_scale: float, col_scale: float) -> tuple[np.ndarray, dict]:
    """Full-resolution A-scan of each label column and the first full-resolution row of each class there:
    ``(ascans, {"needle": rows, "ilm": rows, "rpe": rows})`` (rows NaN where the class is absent)."""
    cols = (np.arange(lab2d.shape[1]) + 0.5) * col_scale - 0.5
    rows = {k: (first_rows(lab2d, c) + 0.5) * row_scale - 0.5 for k, c in LAYERS.items()}
    return cols, rows


def target_rows(rows: dict, p: float) -> np.ndarray:
    """The virtual target layer ``ilm + p (rpe - ilm)`` per column, where both layers are there."""
    return rows["ilm"] + p * (rows["rpe"] - rows["ilm"])


def _thin(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, MAX_POINTS)).round().astype(int)) if n else np.zeros(0, int)


def polyline(x: np.ndarray, y: np.ndarray, max_gap: float = 4.0) -> list[list[list[float]]]:
    """Points (x, y) with NaN y as line segments ``[[[x, y], ...], ...]``, thinned to ``MAX_POINTS``; a segment
    breaks where y is missing or x jumps by more than ``max_gap`` times the median spacing."""
    idx = _thin(len(x))
    x, y = x[idx], y[idx]
    segs, cur = [], []
    dx = np.median(np.diff(x)) if len(x) > 1 else 1.0
    last = None
    for xi, yi in zip(x.tolist(), y.tolist()):
        if yi != yi or (last is not None and xi - last > max_gap * dx):
            if len(cur) > 1:
                segs.append(cur)
            cur = []
        if yi == yi:
            cur.append([round(xi, 2), round(yi, 2)])
            last = xi
    if len(cur) > 1:
        segs.append(cur)
    return segs


def _f(x, k: float = 1.0, nd: int = 2):
    x = float(x)
    return round(x * k, nd) if math.isfinite(x) else None


def overlays(labels: np.ndarray | None, est, slice_index: int, row_scale: float, col_scale: float, step: int,
             p: float) -> dict:
    """The B-scan's overlays in the shown image's pixels: layer lines (segments), the target layer, the tip and
    the ILM / RPE / target points at the tip's A-scan."""
    out = {"needle": [], "ilm": [], "rpe": [], "target": [], "tip": None, "at_tip": None}
    if labels is not None and 0 <= slice_index < labels.shape[0]:
        cols, rows = layer_rows(labels[slice_index], row_scale, col_scale)
        x = cols / step
        for k in LAYERS:
            out[k] = polyline(x, rows[k] / step)
        if p == p:
            out["target"] = polyline(x, target_rows(rows, p) / step)
    f = int(est["flags"])
    if f & F_NEEDLE_FOUND and not f & F_BAD_INPUT and math.isfinite(float(est["tip_row"])):
        out["tip"] = [_f(est["tip_ascan"], 1 / step), _f(est["tip_row"], 1 / step)]
        if f & F_LAYERS_FOUND:
            ilm, rpe = float(est["ilm_row"]), float(est["rpe_row"])
            tgt = ilm + p * (rpe - ilm) if p == p else float("nan")
            out["at_tip"] = {"ilm": _f(ilm, 1 / step), "rpe": _f(rpe, 1 / step), "target": _f(tgt, 1 / step)}
    return out


def depth_sample(est, p: float, t0_ns: int) -> dict:
    """One estimate as the plotted depths (um below the scan's top; relative depth 0 ILM, 1 RPE)."""
    f = int(est["flags"])
    ok = bool(f & F_NEEDLE_FOUND) and bool(f & F_LAYERS_FOUND) and not f & F_BAD_INPUT
    ilm, rpe, tip = float(est["ilm_z_m"]), float(est["rpe_z_m"]), float(est["tip_z_m"])
    tgt = ilm + p * (rpe - ilm) if p == p else float(est["target_z_m"])
    return {
        "t_s": round((int(est["t_acq_ns"]) - t0_ns) / 1e9, 4),
        "frame_seq": int(est["frame_seq"]),
        "valid": ok,
        "tip_um": _f(tip, 1e6, 1),
        "ilm_um": _f(ilm, 1e6, 1),
        "rpe_um": _f(rpe, 1e6, 1),
        "target_um": _f(tgt, 1e6, 1),
        "rel_depth": _f(est["rel_depth"], 1.0, 4),
        "to_rpe_um": _f(rpe - tip, 1e6, 1),
        "to_target_um": _f(tgt - tip, 1e6, 1),
        "target_p": _f(p, 1.0, 3),
        "confidence": _f(est["confidence"], 1.0, 3),
        "perception_ms": _f((int(est["t_pub_ns"]) - int(est["t_frame_done_ns"])) / 1e6, 1.0, 2),
    }


def scene_points(labels: np.ndarray, geom: ScanGeometry, row_scale: float, col_scale: float, p: float) -> dict:
    """The layer point clouds of every slice in scan coordinates (m): ``{"ilm": (N, 3) float32, "rpe": ...,
    "needle": ..., "target": ...}``."""
    n = labels.shape[0]
    acc = {k: [] for k in (*LAYERS, "target")}
    for s in range(n):
        cols, rows = layer_rows(labels[s], row_scale, col_scale)
        idx = _thin(len(cols))
        x = geom.x_of_ascan(cols[idx])
        y = np.full(len(idx), float(geom.y_of_slice(s)))
        for k in LAYERS:
            r = rows[k][idx]
            ok = np.isfinite(r)
            acc[k].append(np.stack([x[ok], y[ok], geom.z_of_row(r[ok])], axis=1))
        if p == p:
            r = target_rows(rows, p)[idx]
            ok = np.isfinite(r)
            acc["target"].append(np.stack([x[ok], y[ok], geom.z_of_row(r[ok])], axis=1))
    return {k: (np.concatenate(v).astype(np.float32) if v else np.zeros((0, 3), np.float32)) for k, v in acc.items()}


def needle_line(est, geom: ScanGeometry, angle_deg: float, length_m: float = 1.5e-3):
    """The needle as (tip, shaft end) in scan coordinates (m): the shaft runs from the tip back up against
    the insertion direction ``(cos a, 0, sin a)``, cut at the scan's top. None without a tip."""
    f = int(est["flags"])
    if not f & F_NEEDLE_FOUND or f & F_BAD_INPUT or not math.isfinite(float(est["tip_z_m"])):
        return None
    a = math.radians(angle_deg)
    tip = np.array([float(geom.x_of_ascan(float(est["tip_ascan"]))), float(geom.y_of_slice(int(est["tip_slice"]))),
                    float(est["tip_z_m"])])
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    t = min(length_m, tip[2] / u[2]) if u[2] > 0 and tip[2] > 0 else length_m
    return tip, tip - t * u


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    """Grayscale uint8 image -> JPEG bytes (Pillow, which matplotlib already needs)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img), mode="L").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()
