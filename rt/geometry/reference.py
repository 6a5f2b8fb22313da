"""Slow, plain NumPy reference implementations of the geometry kernels (for tests and the benchmark).

Each function computes the same quantity as its Numba kernel, written the obvious vectorised-NumPy way
(no shared code with the kernels beyond the constants), so the tests can compare the two. ``chain_ref``
runs the whole chain like ``Geometry.run`` and returns a dict; with ``inpaint="ns"`` it fills the layers
the paper's way (OpenCV Navier-Stokes inpainting of the depth maps, needs ``opencv-python-headless``, a
benchmark-only dependency) instead of the spline fit. Units as in ``retinject.rt.geometry.pipeline``.
"""
from __future__ import annotations

import math

import numpy as np

from retinject.rt.geometry.inpaint import RIDGE_Y  # the one model constant shared with the kernel

M64 = (1 << 64) - 1


# ----------------------------------------------------------------------------------------------- surfaces
def first_occurrence_ref(labels: np.ndarray) -> np.ndarray:
    """(3, S, C) first row of classes 1..3 along each A-scan, -1 where absent."""
    out = np.full((3, labels.shape[0], labels.shape[2]), -1, np.int64)
    for k in range(3):
        m = labels == k + 1
        anyk = m.any(axis=1)
        out[k] = np.where(anyk, m.argmax(axis=1), -1)
    return out


def coarse_rows_ref(first_k: np.ndarray, row_scale: float) -> np.ndarray:
    return np.where(first_k >= 0, first_k * row_scale + 0.5 * (row_scale - 1.0), np.nan)


def edge_refine_ref(intens, s, a0, a1, centre, half_window, smooth, min_contrast):
    nr = intens.shape[1]
    lo = max(int(math.floor(centre - half_window)), smooth)
    hi = min(int(math.ceil(centre + half_window)), nr - smooth)
    if hi - lo < 1 or a1 <= a0:
        return np.nan
    prof = intens[s, :, a0:a1].astype(np.float64).mean(axis=1)
    rr = np.arange(lo, hi + 1)
    score = np.array([prof[r:r + smooth].mean() - prof[r - smooth:r].mean() for r in rr])
    k = int(np.argmax(score))
    if score[k] < min_contrast:
        return np.nan
    sl = score[k - 1] if k > 0 else score[k]
    sr = score[k + 1] if k + 1 < len(score) else score[k]
    den = sl - 2 * score[k] + sr
    delta = float(np.clip(0.5 * (sl - sr) / den, -0.5, 0.5)) if den < 0 else 0.0
    return rr[k] + delta


def refine_rows_ref(intens, coarse, row_scale, col_scale, half_window, smooth, min_contrast, max_ascans, offset=0.0,
                    c_first=0):
    """``coarse``: (S, C) rows of label columns c_first .. c_first + C - 1."""
    out = coarse.copy()
    na = intens.shape[2]
    for s, c in zip(*np.nonzero(np.isfinite(coarse))):
        a_mid = (c + c_first + 0.5) * col_scale
        w = min(col_scale, float(max_ascans))
        a0 = int(math.floor(a_mid - 0.5 * w + 0.5))
        a1 = a0 + max(1, int(w + 0.5))
        a0, a1 = max(a0, 0), min(a1, na)
        r = edge_refine_ref(intens, s, a0, a1, coarse[s, c], half_window + 0.5 * (row_scale - 1.0), smooth, min_contrast)
        if np.isfinite(r):
            out[s, c] = r - offset
    return out


# ----------------------------------------------------------------------------------------------- RANSAC
class XorShift:
    """Same generator as ``retinject.rt.geometry.ransac`` (xorshift64*), in Python integers."""

    def __init__(self, seed: int):
        x = (seed * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & M64
        self.x = x or 0x632BE59BD9B4E019

    def next(self) -> float:
        x = self.x
        x ^= x >> 12
        x ^= (x << 25) & M64
        x ^= x >> 27
        self.x = x
        y = (x * 2685821657736338717) & M64
        return (y >> 11) * (1.0 / 9007199254740992.0)


def _line_dist2(pts, c, d):
    u = pts - c
    t = u @ d
    e = u - t[:, None] * d[None, :]
    return (e * e).sum(axis=1)


def _orient(d):
    if d[2] < -1e-9 or (abs(d[2]) <= 1e-9 and d[0] < 0):
        d = -d
    return d


def fit_line_ref(pts):
    c = pts.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((pts - c).T, bias=True))
    return c, _orient(v[:, -1])


def ransac_line_ref(pts, trials, thr, min_sep, seed, max_score_points):
    """-> (n_inliers, mask, centroid, direction); same sampling as the kernel, NumPy scoring, eigh refits."""
    n = len(pts)
    mask = np.zeros(n, bool)
    if n < 2:
        return 0, mask, None, None
    rng = XorShift(seed)
    stride = 1 if (max_score_points <= 0 or n <= max_score_points) else -(-n // max_score_points)
    sub = pts[::stride]
    best, best_cost, bij = -1, 1e300, None
    for _ in range(trials):
        i = min(int(rng.next() * n), n - 1)
        j = min(int(rng.next() * n), n - 1)
        if i == j:
            continue
        d = pts[j] - pts[i]
        d2 = float(d @ d)
        if d2 < min_sep * min_sep or d2 <= 0:
            continue
        d = d / math.sqrt(d2)
        e2 = _line_dist2(sub, pts[i], d)
        inl = e2 <= thr * thr
        cnt = int(inl.sum())
        cost = float(np.where(inl, e2, thr * thr).sum())
        if cnt > best or (cnt == best and cost < best_cost):
            best, best_cost, bij = cnt, cost, (i, j)
    if bij is None:
        return 0, mask, None, None
    i, j = bij
    c = pts[i].copy()
    d = (pts[j] - pts[i]) / np.linalg.norm(pts[j] - pts[i])
    mask = _line_dist2(pts, c, d) <= thr * thr
    for _ in range(2):
        if mask.sum() < 2:
            break
        c, d = fit_line_ref(pts[mask])
        mask = _line_dist2(pts, c, d) <= thr * thr
    k = int(mask.sum())
    return (k if k >= 2 else 0), mask, c, d


# ----------------------------------------------------------------------------------------------- tip
def tip_ref(pts, pt_s, pt_c, mask, c, d, n_slices, max_gap, min_pts, min_run=None, thr=0.0, max_offset=0.0,
            min_ext_m=0.0):
    """-> (slice, tip_xyz) with the kernel's rule (deepest end of runs >= min_run, highest slice vs the line, the
    extent along the line from every candidate slice's lateral end, slices parallel to the line but up to
    max_offset below it as extent-only candidates)."""
    min_run = max(2, min_pts // 2) if min_run is None else min_run
    cands = []  # (slice, rz, t_end, x_end, res, offset_slice)
    for s in range(n_slices):
        sel = pt_s == s
        idx = np.flatnonzero(sel & mask)
        offset = False
        if len(idx) < min_pts and max_offset > 0 and sel.sum() >= min_pts:
            all_idx = np.flatnonzero(sel)
            u = pts[all_idx] - c
            r = u - (u @ d)[:, None] * d[None, :]
            h = np.linalg.norm(r, axis=1) * np.where(r[:, 2] >= 0, 1.0, -1.0)
            win = (h >= 0) & (h <= max_offset)
            if win.sum() >= min_pts:
                h0 = h[win].mean()
                m = 0
                for _ in range(4):
                    near = np.abs(h - h0) <= thr
                    m = int(near.sum())
                    if m == 0:
                        break
                    h0 = h[near].mean()
                if m >= min_pts and h0 > thr:
                    idx = all_idx[np.abs(h - h0) <= thr]
                    offset = True
        if len(idx) < min_pts:
            continue
        cols = pt_c[idx]
        breaks = np.flatnonzero(np.diff(cols) > max_gap)
        starts = np.r_[0, breaks + 1]
        ends = np.r_[breaks, len(idx) - 1]
        u = pts[idx] - c
        t = u @ d
        res = (u - t[:, None] * d[None, :]).mean(axis=0)
        ok = (ends - starts + 1) >= min_run
        if not ok.any():
            continue
        best_k = max((k for kk, k in zip(ok, range(len(starts))) if kk), key=lambda k: max(t[starts[k]], t[ends[k]]))
        a, b = starts[best_k], ends[best_k]
        t_end, x_end = (t[a], pts[idx[a], 0]) if t[a] > t[b] else (t[b], pts[idx[b], 0])
        cands.append((s, res[2], t_end, x_end, res, offset))
    heights = [cd for cd in cands if not cd[5]]
    if not heights:
        return -1, None
    best = min(heights, key=lambda cd: cd[1])
    t_tip = best[2]
    if abs(d[0]) > 1e-3:
        ext = max([0.0] + [cd[2] - best[2] for cd in cands if cd[0] != best[0]])  # along the axis
        if ext * abs(d[0]) > min_ext_m:
            t_tip += ext
    return best[0], c + t_tip * d + best[4]


# ----------------------------------------------------------------------------------------------- layers
def _bspline_design(nc, n_knots):
    h = (nc - 1.0) / n_knots if nc > 1 else 1.0
    x = np.arange(nc, dtype=float)
    u = x / h
    i = np.clip(np.floor(u).astype(int), 0, n_knots - 1)
    f = u - i
    B = np.zeros((nc, n_knots + 3))
    vals = [(1 - f) ** 3 / 6, (3 * f**3 - 6 * f**2 + 4) / 6, (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6, f**3 / 6]
    for p in range(4):
        B[np.arange(nc), i + p] = vals[p]
    return B


def fit_surface_ref(rows, n_knots, lam, huber, iters):
    """Dense least-squares version of ``inpaint.fit_surface`` (same model, penalty, IRLS and column subset)."""
    ns, nc = rows.shape
    nb = n_knots + 3
    B = _bspline_design(nc, n_knots)
    sc = 0.5 * (ns - 1.0)
    ss = sc if sc > 0 else 1.0
    g1 = (np.arange(ns) - sc) / ss
    obs = np.isfinite(rows)
    if obs.sum() < 4:
        return None
    mean = rows[obs].mean()
    cstep = max(1, nc // (8 * nb))
    cols = np.arange(0, nc, cstep)
    S, C = np.nonzero(obs[:, cols])
    C = cols[C]
    X = np.hstack([B[C], B[C] * g1[S, None]])
    z = rows[S, C] - mean
    D = np.diff(np.eye(nb), 2, axis=0)
    w = np.ones(len(z))
    fit = None
    for it in range(iters):
        if it > 0:
            r = np.abs(z - (fit[S, C] - mean))
            w = np.where(r > huber, huber / np.maximum(r, 1e-300), 1.0)
        wsum = w.sum()
        A = X.T @ (w[:, None] * X)
        pen = lam * wsum / nb
        P = np.zeros((2 * nb, 2 * nb))
        P[:nb, :nb] = pen * D.T @ D
        P[nb:, nb:] = pen * D.T @ D
        P[nb:, nb:] += np.eye(nb) * RIDGE_Y * wsum / nb
        P[:nb, :nb] += np.eye(nb) * 1e-9 * wsum / nb
        coef = np.linalg.solve(A + P, X.T @ (w * z))
        fit = (B @ coef[:nb])[None, :] + g1[:, None] * (B @ coef[nb:])[None, :] + mean
    return fit


def fill_gaps_ref(rows, fit, dx_m, dy_m, decay_m, m_avg=3):
    """Same as ``inpaint.fill_gaps``: inverse-squared-distance interpolation of the residual."""
    out = rows.copy()
    ns, nc = rows.shape
    obs = np.isfinite(rows)
    res = rows - fit
    for s in range(ns):
        c = 0
        while c < nc:
            if obs[s, c]:
                c += 1
                continue
            a = c
            while c < nc and not obs[s, c]:
                c += 1
            b = c - 1

            def edge(c0, step):
                vals = []
                cc = c0
                while 0 <= cc < nc and len(vals) < m_avg and obs[s, cc]:
                    vals.append(res[s, cc])
                    cc += step
                return float(np.mean(vals)) if vals else 0.0

            rl = edge(a - 1, -1) if a > 0 else None
            rr = edge(b + 1, 1) if b < nc - 1 else None
            for k in range(a, b + 1):
                src = [(decay_m, 0.0)]
                if rl is not None:
                    src.append(((k - a + 1) * dx_m, rl))
                if rr is not None:
                    src.append(((b + 1 - k) * dx_m, rr))
                for step in (-1, 1):
                    cand = [s2 for s2 in (range(s - 1, -1, -1) if step < 0 else range(s + 1, ns)) if obs[s2, k]]
                    if cand:
                        src.append((abs(cand[0] - s) * dy_m, res[cand[0], k]))
                w = np.array([1.0 / d**2 for d, _ in src])
                v = np.array([r for _, r in src])
                out[s, k] = fit[s, k] + (w * v).sum() / w.sum()
    return out


def despike_ref(rows, spike):
    r = rows.copy()
    v, a, b = rows[:, 1:-1], rows[:, :-2], rows[:, 2:]
    with np.errstate(invalid="ignore"):
        bad = (np.abs(v - a) > spike) & (np.abs(v - b) > spike) & (np.abs(a - b) < 0.5 * spike)
    r[:, 1:-1][bad] = np.nan
    return r


def ns_inpaint_ref(rows, radius=5):
    """The paper's layer filling: OpenCV Navier-Stokes inpainting of each slice's depth map, then edges."""
    import cv2

    out = rows.copy()
    obs = np.isfinite(rows)
    if not obs.any():
        return out
    lo, hi = np.nanmin(rows), np.nanmax(rows)
    span = max(hi - lo, 1e-6)
    img = np.where(obs, (rows - lo) / span * 65535.0, 0).astype(np.float32)
    # cv2.inpaint takes 8-bit or 32F 1-channel images; treat the (S, C) map as an image (rows: slices)
    mask = (~obs).astype(np.uint8)
    filled = cv2.inpaint(img, mask, radius, cv2.INPAINT_NS)
    out[~obs] = filled[~obs] / 65535.0 * span + lo
    return out


# ----------------------------------------------------------------------------------------------- chain
def slice_direction_ref(pts, slices, d):
    """The line direction from the points' scatter about their own slice's centroid (x-z plane; see
    ``ransac.refit_direction_by_slice``), in the sense of ``d``."""
    xz = pts[:, [0, 2]].copy()
    keep = np.zeros(len(xz), bool)
    for s in np.unique(slices):
        m = slices == s
        if m.sum() >= 2:
            xz[m] -= xz[m].mean(axis=0)
            keep |= m
    if not keep.any():
        return d
    w, v = np.linalg.eigh(xz[keep].T @ xz[keep])
    u = v[:, np.argmax(w)]
    out = np.array([u[0], 0.0, u[1]])
    return out if out @ d >= 0 else -out


def chain_ref(labels, geom, gcfg, intensities=None, row_scale=1.0, col_scale=1.0, target_p=0.6, inpaint="spline"):
    """The whole chain in NumPy. ``gcfg``: the ``[geometry]`` config section. Returns a dict of results."""
    sp = geom.spacing
    ax, lat = sp.axial_m, sp.lateral_m
    ns, nr, nc = labels.shape
    first = first_occurrence_ref(labels)
    rows = np.stack([coarse_rows_ref(first[k], row_scale) for k in range(3)])
    refine = intensities is not None and gcfg.refine and (row_scale > 1 or col_scale > 1)
    if refine:
        contrast = gcfg.refine_min_contrast / (255.0 if intensities.dtype != np.uint8 else 1.0)
        rows[0] = refine_rows_ref(intensities, rows[0], row_scale, col_scale, gcfg.refine_window_rows, 2, contrast, 2)
    ilm, rpe = rows[1], rows[2]
    with np.errstate(invalid="ignore"):
        rpe = np.where(rpe <= ilm, np.nan, rpe)
    S, C = np.nonzero(np.isfinite(rows[0]))
    pts = np.stack([((C + 0.5) * col_scale - 0.5) * lat, np.zeros(len(C)), rows[0][S, C] * ax], axis=1)
    res = {"needle_found": False, "n_needle_points": len(pts), "n_inliers": 0, "tip_slice": -1}
    thr = gcfg.ransac_threshold_rows * ax + (0.0 if refine else 0.5 * (row_scale - 1.0) * ax)
    tip_s = -1
    if len(pts) >= gcfg.min_needle_points:
        k, mask, c, d = ransac_line_ref(pts, gcfg.ransac_trials, thr, gcfg.ransac_min_sep_ascans * lat,
                                        gcfg.ransac_seed, gcfg.ransac_max_score_points)
        res["n_inliers"] = k
        if k >= 2:
            d = slice_direction_ref(pts[mask], S[mask], d)
        if k >= gcfg.min_needle_points:
            gap = max(1, int(gcfg.tip_max_gap_ascans / col_scale + 0.5))
            tip_s, tip = tip_ref(pts, S, C, mask, c, d, ns, gap, gcfg.tip_min_slice_points, thr=thr,
                                 max_offset=gcfg.tip_slice_offset_rows * ax,
                                 min_ext_m=gcfg.tip_max_gap_ascans * lat)
    if refine and gcfg.refine_ilm and tip_s >= 0:  # the ILM near the tip, minus the edge lag (see pipeline)
        ct = int(math.floor((tip[0] / lat + 0.5) / col_scale))
        hw_c = int(math.ceil(gcfg.ilm_refine_halfwidth_um * 1e-6 / (col_scale * lat)))
        c0, c1 = max(ct - hw_c, 0), min(ct + hw_c + 1, nc)
        ilm = ilm.copy()
        ilm[:, c0:c1] = refine_rows_ref(intensities, ilm[:, c0:c1], row_scale, col_scale, gcfg.refine_window_rows, 2,
                                        contrast, 4, gcfg.ilm_edge_offset_rows, c_first=c0)
    with np.errstate(invalid="ignore"):
        if gcfg.drop_shadowed_layers and (intensities is not None or row_scale > 1 or col_scale > 1):
            contrast_ = (gcfg.refine_min_contrast / (255.0 if intensities.dtype != np.uint8 else 1.0)
                         if intensities is not None else 0.0)  # under its end
            for lay in (ilm, rpe):  # with its edge seen
                for s_, c_ in zip(*np.nonzero(lay > rows[0])):
                    near = intensities is not None and tip_s >= 0 and abs((c_ + 0.5) * col_scale - 0.5 - tip[0] / lat) * lat <= gcfg.thin_end_um * 1e-6
                    a_mid = (c_ + 0.5) * col_scale
                    w = min(col_scale, 4.0)
                    a0 = max(int(math.floor(a_mid - 0.5 * w + 0.5)), 0)
                    a1 = min(a0 + max(1, int(w + 0.5)), intensities.shape[2])
                    hw = gcfg.refine_window_rows + 0.5 * (row_scale - 1.0)
                    if not (near and np.isfinite(edge_refine_ref(intensities, s_, a0, a1, lay[s_, c_], hw, 2, contrast_))):
                        lay[s_, c_] = np.nan
    ilm = despike_ref(ilm, gcfg.despike_rows)
    rpe = despike_ref(rpe, gcfg.despike_rows)
    nk = max(1, min(gcfg.inpaint_knots, nc // 4))
    filled = []
    for layer in (ilm, rpe):
        if np.isfinite(layer).sum() < gcfg.min_layer_points:
            filled.append(None)
            continue
        if inpaint == "ns":
            filled.append(ns_inpaint_ref(layer))
        else:
            fit = fit_surface_ref(layer, nk, gcfg.inpaint_smoothing, gcfg.inpaint_huber_rows, 2)
            filled.append(None if fit is None else
                          fill_gaps_ref(layer, fit, col_scale * lat, sp.slice_m, gcfg.inpaint_decay_um * 1e-6))
    res["ilm_filled"], res["rpe_filled"] = filled
    obs_ilm = ilm[np.isfinite(ilm)]
    res["ilm_median_row"] = float(np.median(obs_ilm)) if len(obs_ilm) >= gcfg.min_layer_points else float("nan")
    if tip_s >= 0:
        a_tip, r_tip = tip[0] / lat, tip[2] / ax
        if not refine and col_scale > 1 and d[0] != 0:  # coarse-pixel slope correction (see pipeline)
            r_tip += abs((d[2] / ax) / (d[0] / lat)) * 0.5 * (col_scale - 1.0)
        res.update(needle_found=True, tip_slice=tip_s, tip_ascan=a_tip, tip_row=r_tip)
        if filled[0] is not None and filled[1] is not None:
            cf = (a_tip + 0.5) / col_scale - 0.5
            xs = np.arange(nc)
            il = float(np.interp(cf, xs, filled[0][tip_s]))
            rp = float(np.interp(cf, xs, filled[1][tip_s]))
            if col_scale > 1:
                c = int(math.floor(cf + 0.5))
                c0, c1 = max(c - 1, 0), min(c + 1, nc - 1)
                for name, f in (("il", filled[0][tip_s]), ("rp", filled[1][tip_s])):
                    sl = abs(f[c1] - f[c0]) / (c1 - c0) if c1 > c0 else 0.0
                    corr = sl / col_scale * 0.5 * (col_scale - 1.0)
                    if name == "il":
                        if not (refine and gcfg.refine_ilm):  # refined rows are at the column centre
                            il += corr
                    else:
                        rp += corr
            if rp > il:
                res.update(ilm_row=il, rpe_row=rp, rel_depth=(r_tip - il) / (rp - il))
    return res
