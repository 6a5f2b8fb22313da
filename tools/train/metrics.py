"""Segmentation metrics (numpy only, no torch): per-class Dice and surface errors at the tip A-scan.

Surface estimates from coarse labels (``row_scale`` x ``col_scale`` full-resolution pixels per label pixel):
the first label row ``r`` of a class along an A-scan stands for full-resolution row ``r*row_scale +
(row_scale - 1)/2`` (the middle of the block; the surface lies somewhere inside it). At the tip A-scan of the
tip's slice (ground truth):

* needle — the first needle row in that column (the needle's top surface there) vs the tip row; and the
  estimated tip point (the right-most needle column of the slice, its first needle row) vs the true tip,
  as depth error (rows) and lateral error (A-scans);
* ILM / RPE — the first row of the class in that column; where the needle shadows it, linear interpolation
  between the nearest columns on either side that show the class (a simple stand-in for the geometry's
  inpainting; ``retinject.rt.geometry`` refines both on full-resolution intensities).

Errors are absolute, in um (rows times the axial spacing), grouped by the ground-truth phase
(outside / border / inside; ``none`` frames have no needle and only count for Dice and false needles).
"""
from __future__ import annotations

import numpy as np

CLASSES = ("background", "needle", "ilm", "rpe")


def dice_counts(pred: np.ndarray, ref: np.ndarray, n_classes: int = 4) -> np.ndarray:
    """(n_classes, 3) int64 [intersection, |pred|, |ref|] summed over the arrays."""
    out = np.zeros((n_classes, 3), np.int64)
    for c in range(n_classes):
        p = pred == c
        r = ref == c
        out[c] = (np.count_nonzero(p & r), np.count_nonzero(p), np.count_nonzero(r))
    return out


def dice_from_counts(counts: np.ndarray) -> dict[str, float]:
    d = {}
    for c, name in enumerate(CLASSES[: len(counts)]):
        i, p, r = counts[c]
        d[name] = float(2 * i / (p + r)) if (p + r) > 0 else 1.0
    return d


def _first_row(col: np.ndarray, cls: int) -> int:
    hit = np.flatnonzero(col == cls)
    return int(hit[0]) if hit.size else -1


def surface_row_at(labels2d: np.ndarray, cls: int, c: int, row_scale: float, interpolate: bool = True) -> float:
    """Full-resolution row of class ``cls`` at label column ``c`` of one slice (NaN if not found)."""
    W = labels2d.shape[1]
    if not (0 <= c < W):
        return float("nan")
    half = (row_scale - 1) / 2.0
    r = _first_row(labels2d[:, c], cls)
    if r >= 0:
        return r * row_scale + half
    if not interpolate:
        return float("nan")
    hit = (labels2d == cls)
    present = hit.any(axis=0)
    cols = np.flatnonzero(present)
    if cols.size == 0:
        return float("nan")
    left = cols[cols < c]
    right = cols[cols > c]
    if left.size and right.size:
        cl, cr = left[-1], right[0]
        rl, rr = hit[:, cl].argmax(), hit[:, cr].argmax()
        return (rl + (rr - rl) * (c - cl) / (cr - cl)) * row_scale + half
    cn = left[-1] if left.size else right[0]
    return hit[:, cn].argmax() * row_scale + half


def tip_estimate(labels2d: np.ndarray, row_scale: float, col_scale: float, min_pixels: int = 3):
    """(row, ascan) full-resolution estimate of the needle tip in one slice: the right-most needle column and
    its first needle row (block middles); None when fewer than ``min_pixels`` needle pixels."""
    hit = labels2d == 1
    if np.count_nonzero(hit) < min_pixels:
        return None
    cols = np.flatnonzero(hit.any(axis=0))
    c = cols[-1]
    r = hit[:, c].argmax()
    return r * row_scale + (row_scale - 1) / 2.0, c * col_scale + (col_scale - 1) / 2.0


class SurfaceErrors:
    """Accumulates per-phase surface errors (um) over frames."""

    KEYS = ("needle", "tip_depth", "tip_lateral", "ilm", "rpe")

    def __init__(self, axial_um: float, lateral_um: float):
        self.axial_um = float(axial_um)
        self.lateral_um = float(lateral_um)
        self.err: dict[str, dict[str, list]] = {}
        self.missing: dict[str, dict[str, int]] = {}
        self.false_needle = 0
        self.n_none = 0

    def add(self, labels: np.ndarray, truth, row_scale: float, col_scale: float) -> None:
        """``labels`` (S, H, W) coarse labels of one frame; ``truth`` a ``FrameTruth``."""
        if truth.phase == "none":
            self.n_none += 1
            self.false_needle += int(np.count_nonzero(labels == 1) >= 3)
            return
        ph = truth.phase
        e = self.err.setdefault(ph, {k: [] for k in self.KEYS})
        m = self.missing.setdefault(ph, {k: 0 for k in self.KEYS})
        sl = labels[truth.tip_slice]
        c = int(np.floor(truth.tip_ascan / col_scale))

        def put(key, val, ref, scale):
            if np.isfinite(val):
                e[key].append(abs(val - ref) * scale)
            else:
                m[key] += 1

        if truth.needle_visible and 0 <= truth.tip_row:
            put("needle", surface_row_at(sl, 1, c, row_scale, interpolate=False), truth.tip_row, self.axial_um)
            t = tip_estimate(sl, row_scale, col_scale)
            if t is None:
                m["tip_depth"] += 1
                m["tip_lateral"] += 1
            else:
                put("tip_depth", t[0], truth.tip_row, self.axial_um)
                put("tip_lateral", t[1], truth.tip_ascan, self.lateral_um)
        put("ilm", surface_row_at(sl, 2, c, row_scale), truth.ilm_row, self.axial_um)
        put("rpe", surface_row_at(sl, 3, c, row_scale), truth.rpe_row, self.axial_um)

    def summary(self) -> dict:
        out = {}
        for ph in ("outside", "border", "inside"):
            if ph not in self.err:
                continue
            out[ph] = {}
            for k in self.KEYS:
                v = np.asarray(self.err[ph][k])
                out[ph][k] = {"n": int(v.size), "missing": int(self.missing[ph][k]),
                              "mean_um": float(v.mean()) if v.size else None,
                              "p95_um": float(np.percentile(v, 95)) if v.size else None}
        out["none"] = {"frames": self.n_none, "false_needle_frames": self.false_needle}
        return out


def format_surface_table(summary: dict) -> str:
    """Human-readable table of ``SurfaceErrors.summary()``."""
    lines = [f"{'phase':8s} {'surface':12s} {'n':>4s} {'miss':>4s} {'mean um':>8s} {'p95 um':>8s}"]
    for ph in ("outside", "border", "inside"):
        if ph not in summary:
            continue
        for k, v in summary[ph].items():
            mean = f"{v['mean_um']:.1f}" if v["mean_um"] is not None else "-"
            p95 = f"{v['p95_um']:.1f}" if v["p95_um"] is not None else "-"
            lines.append(f"{ph:8s} {k:12s} {v['n']:4d} {v['missing']:4d} {mean:>8s} {p95:>8s}")
    n = summary.get("none", {})
    lines.append(f"no-needle frames: {n.get('frames', 0)}, with a false needle: {n.get('false_needle_frames', 0)}")
    return "\n".join(lines)
