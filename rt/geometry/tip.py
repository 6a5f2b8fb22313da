"""Needle tip: per-slice candidates along the fitted line, the paper's "highest is nearest the centre" rule,
and the full-resolution refinement of the tip end along the line.

Per slice, the inlier needle points (in column order) are split into runs separated by more than
``max_gap`` label columns; the deepest end (largest line parameter ``t``) of any run with at least
``min_run`` points is the slice's tip candidate (short isolated runs beyond the tip are spurs). A slice whose
points run parallel to the line but below its inlier band (off the needle's axis) is an extent-only candidate.
The needle's cross-section is a circle, so the slice nearest its centre sees the top surface highest: among
line-inlier slices with at least ``min_pts`` run points, the one whose run lies highest relative to the fitted
line (most negative mean z residual) is chosen, and the tip is on the line shifted by that slice's mean
residual - at the slice's own end, or further where another candidate slice's needle reaches further
along the axis (the extent is decided by all the needle evidence: a slice labelled only part of the way does not cut
the tip short). Slices where the needle is not visible simply have no candidate.
``@njit(cache=True, nogil=True)``, no allocation.
"""
from __future__ import annotations

import numpy as np
from numba import njit

# columns of the candidate table cand[s, :]
C_COUNT = 0  # inlier points in the slice (0: no candidate)
C_TEND = 1  # line parameter of the tip end (m)
C_RX = 2  # mean residual vector of the run (m)
C_RY = 3
C_RZ = 4
C_NSL = 5  # inliers in the slice
C_XEND = 6  # x (m) of the tip-end point (the lateral end of the slice's needle evidence; diagnostics)
C_OFFSET = 7  # 1: a slice parallel to the line but off it (its points are not RANSAC inliers): extent only
N_CAND = 8


@njit(cache=True, nogil=True)
def _signed_offset(pts, k, cx, cy, cz, dx, dy, dz):
    """Perpendicular distance (m) of point k from the line, positive below it (deeper), negative above."""
    ux = pts[k, 0] - cx
    uy = pts[k, 1] - cy
    uz = pts[k, 2] - cz
    t = ux * dx + uy * dy + uz * dz
    rx = ux - t * dx
    ry = uy - t * dy
    rz = uz - t * dz
    d = np.sqrt(rx * rx + ry * ry + rz * rz)
    return d if rz >= 0.0 else -d


@njit(cache=True, nogil=True)
def _slice_runs(pts, pt_c, i, j, mask, use_mask, h0, thr, line, max_gap, min_run):
    """Runs of slice points [i, j): the RANSAC inliers (use_mask) or the points within thr of the line shifted
    by h0 (m, perpendicular). -> (points, t_end, x_end, mean residual x, y, z); t_end -1e300 if no run has
    >= min_run points."""
    cx, cy, cz, dx, dy, dz = line[0], line[1], line[2], line[3], line[4], line[5]
    run_len = 0
    run_a = -1
    last = -1
    nsl = 0
    t_end = -1e300
    x_end = 0.0
    rx = 0.0
    ry = 0.0
    rz = 0.0
    for k in range(i, j + 1):
        close_run = k == j
        if not close_run:
            if use_mask:
                if not mask[k]:
                    continue
            else:
                h = _signed_offset(pts, k, cx, cy, cz, dx, dy, dz)
                if h - h0 > thr or h0 - h > thr:
                    continue
            if run_len > 0 and pt_c[k] - pt_c[last] > max_gap:
                close_run = True
        if close_run and run_len >= min_run:
            ta = (pts[run_a, 0] - cx) * dx + (pts[run_a, 1] - cy) * dy + (pts[run_a, 2] - cz) * dz
            tb = (pts[last, 0] - cx) * dx + (pts[last, 1] - cy) * dy + (pts[last, 2] - cz) * dz
            te = ta if ta > tb else tb
            if te > t_end:
                t_end = te
                x_end = pts[run_a, 0] if ta > tb else pts[last, 0]
        if k == j:
            break
        if close_run or run_len == 0:
            run_len = 1
            run_a = k
        else:
            run_len += 1
        last = k
        nsl += 1
        ux = pts[k, 0] - cx
        uy = pts[k, 1] - cy
        uz = pts[k, 2] - cz
        t = ux * dx + uy * dy + uz * dz
        rx += ux - t * dx
        ry += uy - t * dy
        rz += uz - t * dz
    if nsl > 0:
        rx /= nsl
        ry /= nsl
        rz /= nsl
    return nsl, t_end, x_end, rx, ry, rz


@njit(cache=True, nogil=True)
def tip_candidates(pts, pt_s, pt_c, n, mask, line, n_slices, max_gap, min_run, cand, min_pts=0, thr=0.0,
                   max_offset=0.0):
    """Fill cand (n_slices, N_CAND). Points must be ordered by slice, then column.

    Per slice: inliers are split into runs at column gaps > max_gap; the tip end is the deepest end (largest
    line parameter t) of any run with >= min_run points, so a needle broken by a few misfits keeps its tip
    piece while isolated spurs beyond the tip (short runs) are ignored. The residual (slice offset from the
    line) is the mean over all the slice's inliers. C_COUNT = the slice's inliers.

    A slice with fewer than ``min_pts`` inliers whose needle points run parallel to the line but lower, by up
    to ``max_offset`` (m; a slice off the needle's axis sees its top lower, beyond a line fit's ``thr``), is a
    candidate too, with the points within ``thr`` of its own offset line (found by a mean shift from the mean
    offset of its points 0..max_offset below the line); it is marked C_OFFSET = 1: it tells how far the needle
    reaches, never the tip's height.
    """
    for s in range(n_slices):
        for j in range(N_CAND):
            cand[s, j] = 0.0
    cx, cy, cz, dx, dy, dz = line[0], line[1], line[2], line[3], line[4], line[5]
    i = 0
    while i < n:
        s = pt_s[i]
        j = i
        nin = 0
        while j < n and pt_s[j] == s:
            if mask[j]:
                nin += 1
            j += 1
        # points of slice s are [i, j)
        use_mask = True
        h0 = 0.0
        if nin < min_pts and max_offset > 0.0 and j - i >= min_pts:
            acc = 0.0
            m = 0
            for k in range(i, j):
                h = _signed_offset(pts, k, cx, cy, cz, dx, dy, dz)
                if 0.0 <= h <= max_offset:
                    acc += h
                    m += 1
            if m >= min_pts:
                h0 = acc / m
                for _ in range(4):  # mean shift onto the densest offset
                    acc = 0.0
                    m = 0
                    for k in range(i, j):
                        h = _signed_offset(pts, k, cx, cy, cz, dx, dy, dz)
                        if h - h0 <= thr and h0 - h <= thr:
                            acc += h
                            m += 1
                    if m == 0:
                        break
                    h0 = acc / m
                if m >= min_pts and h0 > thr:
                    use_mask = False
        nsl, t_end, x_end, rx, ry, rz = _slice_runs(pts, pt_c, i, j, mask, use_mask, h0, thr, line, max_gap, min_run)
        if nsl > 0 and t_end > -1e300 and 0 <= s < n_slices:
            cand[s, C_COUNT] = nsl
            cand[s, C_TEND] = t_end
            cand[s, C_RX] = rx
            cand[s, C_RY] = ry
            cand[s, C_RZ] = rz
            cand[s, C_NSL] = nsl
            cand[s, C_XEND] = x_end
            cand[s, C_OFFSET] = 0.0 if use_mask else 1.0
        i = j


@njit(cache=True, nogil=True)
def select_tip(cand, line, n_slices, min_pts, tip_xyz, min_ext_m=0.0):
    """The paper's rule: the highest candidate (relative to the line) is nearest the needle's centre.

    The tip's height is the chosen slice's; its extent along the line is decided by the needle evidence of
    every candidate slice: the needle ends where the furthest of them ends along the axis (the line parameter of
    its end: an off-centre slice sees a lower generator of the cylinder, which a blunt cannula's flat end cuts at
    the same axial station - laterally it ends earlier - and a bevel or a rounded end earlier still, so this does
    not overshoot; a slice in which the needle is labelled only part of its way - an annotator stopping at the
    ILM, a segmenter missing the needle in tissue - no longer cuts the tip short) when that is more than
    ``min_ext_m`` (m, laterally) beyond the chosen slice's own end (less is the needle's motion between the slices' acquisitions, or label
    quantisation). Returns the chosen slice (-1: no slice has >= min_pts
    inliers) and fills tip_xyz (m); ``extension_m`` says how far the other slices carried the tip.
    """
    best = -1
    best_rz = 1e300
    for s in range(n_slices):
        if cand[s, C_COUNT] >= min_pts and cand[s, C_OFFSET] == 0.0 and cand[s, C_RZ] < best_rz:
            best_rz = cand[s, C_RZ]
            best = s
    if best < 0:
        tip_xyz[0] = np.nan
        tip_xyz[1] = np.nan
        tip_xyz[2] = np.nan
        return -1
    t = cand[best, C_TEND]
    dx = line[3]
    if dx > 1e-3 or dx < -1e-3:  # (a needle along the A-scans has no lateral extent to compare)
        ext = 0.0  # along the line, past the chosen slice's own end
        for s in range(n_slices):
            if s != best and cand[s, C_COUNT] >= min_pts:
                e = cand[s, C_TEND] - cand[best, C_TEND]  # along the needle's axis (a blunt cannula's flat end)
                if e > ext:
                    ext = e
        if ext * abs(dx) > min_ext_m:  # (slices a few A-scans apart: the needle moved while they were acquired)
            t += ext
    tip_xyz[0] = line[0] + t * line[3] + cand[best, C_RX]
    tip_xyz[1] = line[1] + t * line[4] + cand[best, C_RY]
    tip_xyz[2] = line[2] + t * line[5] + cand[best, C_RZ]
    return best


@njit(cache=True, nogil=True)
def extension_m(cand, line, best, tip_xyz):
    """How far (m, along the line) the other slices' evidence carried the tip past the chosen slice's own end."""
    t = (tip_xyz[0] - line[0] - cand[best, C_RX]) * line[3] + (tip_xyz[1] - line[1] - cand[best, C_RY]) * line[4] \
        + (tip_xyz[2] - line[2] - cand[best, C_RZ]) * line[5]
    return t - cand[best, C_TEND]


@njit(cache=True, nogil=True)
def _sample_band(intens, s, a, r, band, slack):
    """Brightest mean of ``band`` consecutive rows starting within [r - slack, r + slack] at the nearest
    A-scan to a (the needle's top echo, robust to a line that is a few rows off). NaN outside the volume."""
    nr = intens.shape[1]
    na = intens.shape[2]
    ai = int(np.floor(a + 0.5))
    ri = int(np.floor(r + 0.5))
    if ai < 0 or ai >= na:
        return np.nan
    lo = ri - slack
    hi = ri + slack
    if lo < 0:
        lo = 0
    if hi + band > nr:
        hi = nr - band
    if hi < lo:
        return np.nan
    best = -1.0
    for r0 in range(lo, hi + 1):
        acc = 0.0
        for k in range(band):
            acc += intens[s, r0 + k, ai]
        if acc > best:
            best = acc
    return best / band


@njit(cache=True, nogil=True)
def _sample_shadow(intens, s, a, r, off, rows):
    """Mean of ``rows`` rows starting ``off`` rows below row r at the nearest A-scan to a: inside the needle's
    shadow while the needle is above, tissue (or vitreous) beyond its tip. NaN outside the volume."""
    nr = intens.shape[1]
    na = intens.shape[2]
    ai = int(np.floor(a + 0.5))
    r0 = int(np.floor(r + 0.5)) + off
    if ai < 0 or ai >= na or r0 < 0 or r0 >= nr:
        return np.nan
    r1 = r0 + rows
    if r1 > nr:
        r1 = nr
    acc = 0.0
    for q in range(r0, r1):
        acc += intens[s, q, ai]
    return acc / (r1 - r0)


@njit(cache=True, nogil=True)
def _step_score(prof, m, k, smooth, w):
    """Bright-to-dark step of the band (prof[:m]) at k plus ``w`` times the dark-to-bright step of the shadow
    (prof[m:2m]) at k: means of ``smooth`` samples up to k and after k. NaN where the band leaves the volume;
    the shadow term counts only where its samples are all finite."""
    sb = 0.0
    sa = 0.0
    hb = 0.0
    ha = 0.0
    sh_ok = w > 0.0
    for q in range(smooth):
        vb = prof[k - q]
        va = prof[k + 1 + q]
        if not (np.isfinite(vb) and np.isfinite(va)):
            return np.nan
        sb += vb
        sa += va
        if sh_ok:
            xb = prof[m + k - q]
            xa = prof[m + k + 1 + q]
            if np.isfinite(xb) and np.isfinite(xa):
                hb += xb
                ha += xa
            else:
                sh_ok = False
    d = (sb - sa) / smooth
    if sh_ok:
        d += w * (ha - hb) / smooth
    return d


@njit(cache=True, nogil=True)
def _rise_end(prof, m, k0, smooth, clear, frac):
    """Where the shadow (prof[m:2m]) that rises at k0 reaches ``frac`` of the way from its dark level (mean of
    ``smooth`` samples up to k0) to the tissue's level (the brightest mean of ``smooth`` samples starting within
    ``clear`` samples after k0), on a 3-sample running mean, sub-sample by linear interpolation, at most
    ``clear`` samples after k0. NaN where the samples are not finite."""
    dark = 0.0
    for q in range(smooth):
        v = prof[m + k0 - q]
        if not np.isfinite(v):
            return np.nan
        dark += v
    dark /= smooth
    hi = k0 + clear
    if hi > m - smooth - 1:
        hi = m - smooth - 1
    lit = -1e30
    for k in range(k0, hi + 1):
        acc = 0.0
        for q in range(smooth):
            acc += prof[m + k + 1 + q]
        if np.isfinite(acc) and acc / smooth > lit:
            lit = acc / smooth
    if not lit > dark:
        return np.nan
    thr = dark + frac * (lit - dark)
    prev = np.nan
    for k in range(k0, hi + 1):
        kl = k - 1 if k >= 1 else 0
        rm = (prof[m + kl] + prof[m + k] + prof[m + k + 1]) / 3.0
        if not np.isfinite(rm):
            return np.nan
        if rm >= thr:
            if k > k0 and np.isfinite(prev) and rm > prev:
                return k - 1 + (thr - prev) / (rm - prev)
            return float(k)
        prev = rm
    return float(hi)


@njit(cache=True, nogil=True)
def refine_tip_end(intens, s, a_tip, r_tip, ua, ur, search_px, band, slack, smooth, min_drop, prof,
                   shadow_rows=0, shadow_w=0.0, clear=0, frac=0.85, first_frac=0.0):
    """Shift (in full-res pixels along the unit direction (ua, ur) in (A-scan, row)) of the tip end.

    Samples, along the line from ``-search_px`` to ``+search_px`` around the coarse tip, the needle's bright top
    band (brightest ``band``-row mean within +/- ``slack`` rows) and, with ``shadow_rows`` > 0, the mean of
    ``shadow_rows`` rows starting ``band + slack`` rows below the line (the needle's shadow, which ends at the
    tip: in tissue the strongest cue, where the band's contrast to the bright retina beyond the tip is weak).
    Returns the position of the largest step score (band drop + ``shadow_w`` x shadow rise, each the mean of
    ``smooth`` samples up to k minus the mean after) - with ``first_frac`` > 0 the first local maximum from the
    shaft's side of at least ``first_frac`` x the largest -, sub-pixel by a parabola; NaN when the score is below
    ``min_drop`` or the samples leave the volume. With ``clear`` > 0, where that step is the shadow's more than
    the band's (in tissue, where the bright retina beyond the tip leaves the band little contrast): the end of
    the shadow's rise instead (``_rise_end``, up to ``clear`` samples further). The needle's thin end shadows
    less and less towards its point, so the shadow rises over up to ``clear`` samples behind the tip and ends
    there, and a step detector finds the rise's middle. ``prof``: work buffer of >= 2 * (2*search_px+1) floats.
    """
    m = 2 * search_px + 1
    if prof.shape[0] < 2 * m:
        return np.nan
    w = shadow_w if shadow_rows > 0 else 0.0
    for k in range(m):
        t = k - search_px
        a = a_tip + t * ua
        r = r_tip + t * ur
        prof[k] = _sample_band(intens, s, a, r, band, slack)
        prof[m + k] = _sample_shadow(intens, s, a, r, band + slack, shadow_rows) if w > 0.0 else np.nan
    best = -1e30
    bk = -1
    for k in range(smooth - 1, m - smooth):
        d = _step_score(prof, m, k, smooth, w)
        if np.isfinite(d) and d > best:
            best = d
            bk = k
    if bk < 0 or best < min_drop:
        return np.nan
    if first_frac > 0.0:
        # the needle's evidence runs unbroken from the shaft to the tip: its end is the first strong step from the
        # shaft's side (a local maximum of at least first_frac x the strongest and min_drop); further along the
        # line lie the tissue's own layers, whose steps can be larger (a bright NFL beyond the tip, then darker)
        lim = first_frac * best
        if lim < min_drop:
            lim = min_drop
        prev = np.nan
        for k in range(smooth - 1, bk):
            d = _step_score(prof, m, k, smooth, w)
            if np.isfinite(d) and d >= lim and (not np.isfinite(prev) or d >= prev):
                nx = _step_score(prof, m, k + 1, smooth, w)
                if not (nx > d):  # (NaN next: a maximum at the band's end)
                    best = d
                    bk = k
                    break
            prev = d
    if w > 0.0 and clear > 0:
        hb = 0.0
        ha = 0.0
        bb = 0.0
        ba = 0.0
        for q in range(smooth):
            hb += prof[m + bk - q]
            ha += prof[m + bk + 1 + q]
            bb += prof[bk - q]
            ba += prof[bk + 1 + q]
        rise = w * (ha - hb) / smooth
        if np.isfinite(rise) and rise >= min_drop and rise > (bb - ba) / smooth:
            e = _rise_end(prof, m, bk, smooth, clear, frac)
            if np.isfinite(e):
                return e - search_px
    # parabola through the neighbouring scores
    sl = np.nan
    sr = np.nan
    if bk - 1 >= smooth - 1:
        sl = _step_score(prof, m, bk - 1, smooth, w)
    if bk + 1 < m - smooth:
        sr = _step_score(prof, m, bk + 1, smooth, w)
    delta = 0.0
    if np.isfinite(sl) and np.isfinite(sr):
        den = sl - 2.0 * best + sr
        if den < 0.0:
            delta = 0.5 * (sl - sr) / den
            if delta > 0.5:
                delta = 0.5
            elif delta < -0.5:
                delta = -0.5
    return (bk - search_px) + delta
