"""Needle tip: per-slice candidates along the fitted line, the paper's "highest is nearest the centre" rule,
and the full-resolution refinement of the tip end along the line.

Per slice, the inlier needle points (in column order) are split into runs separated by more than
``max_gap`` label columns; the deepest end (largest line parameter ``t``) of any run with at least
``min_run`` points is the slice's tip candidate (short isolated runs beyond the tip are spurs). The needle's cross-section is a circle, so the
slice nearest its centre sees the top surface highest: among slices with at least ``min_pts`` run points,
the one whose run lies highest relative to the fitted line (most negative mean z residual) is chosen, and
the tip is that slice's end on the line shifted by the slice's mean residual. Slices where the needle is
not visible simply have no candidate. ``@njit(cache=True, nogil=True)``, no allocation.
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
N_CAND = 6


@njit(cache=True, nogil=True)
def tip_candidates(pts, pt_s, pt_c, n, mask, line, n_slices, max_gap, min_run, cand):
    """Fill cand (n_slices, N_CAND). Points must be ordered by slice, then column.

    Per slice: inliers are split into runs at column gaps > max_gap; the tip end is the deepest end (largest
    line parameter t) of any run with >= min_run points, so a needle broken by a few misfits keeps its tip
    piece while isolated spurs beyond the tip (short runs) are ignored. The residual (slice offset from the
    line) is the mean over all the slice's inliers. C_COUNT = the slice's inliers.
    """
    for s in range(n_slices):
        for j in range(N_CAND):
            cand[s, j] = 0.0
    cx, cy, cz, dx, dy, dz = line[0], line[1], line[2], line[3], line[4], line[5]
    i = 0
    while i < n:
        s = pt_s[i]
        j = i
        while j < n and pt_s[j] == s:
            j += 1
        # points of slice s are [i, j)
        run_len = 0
        run_a = -1
        last = -1
        nsl = 0
        t_end = -1e300
        rx = 0.0
        ry = 0.0
        rz = 0.0
        for k in range(i, j + 1):
            close_run = k == j
            if not close_run:
                if not mask[k]:
                    continue
                if run_len > 0 and pt_c[k] - pt_c[last] > max_gap:
                    close_run = True
            if close_run and run_len >= min_run:
                ta = (pts[run_a, 0] - cx) * dx + (pts[run_a, 1] - cy) * dy + (pts[run_a, 2] - cz) * dz
                tb = (pts[last, 0] - cx) * dx + (pts[last, 1] - cy) * dy + (pts[last, 2] - cz) * dz
                te = ta if ta > tb else tb
                if te > t_end:
                    t_end = te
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
        if nsl > 0 and t_end > -1e300 and 0 <= s < n_slices:
            cand[s, C_COUNT] = nsl
            cand[s, C_TEND] = t_end
            cand[s, C_RX] = rx / nsl
            cand[s, C_RY] = ry / nsl
            cand[s, C_RZ] = rz / nsl
            cand[s, C_NSL] = nsl
        i = j


@njit(cache=True, nogil=True)
def select_tip(cand, line, n_slices, min_pts, tip_xyz):
    """The paper's rule: the highest candidate (relative to the line) is nearest the needle's centre.

    Returns the chosen slice (-1: no slice has >= min_pts inliers) and fills tip_xyz (m).
    """
    best = -1
    best_rz = 1e300
    for s in range(n_slices):
        if cand[s, C_COUNT] >= min_pts and cand[s, C_RZ] < best_rz:
            best_rz = cand[s, C_RZ]
            best = s
    if best < 0:
        tip_xyz[0] = np.nan
        tip_xyz[1] = np.nan
        tip_xyz[2] = np.nan
        return -1
    t = cand[best, C_TEND]
    tip_xyz[0] = line[0] + t * line[3] + cand[best, C_RX]
    tip_xyz[1] = line[1] + t * line[4] + cand[best, C_RY]
    tip_xyz[2] = line[2] + t * line[5] + cand[best, C_RZ]
    return best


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
def refine_tip_end(intens, s, a_tip, r_tip, ua, ur, search_px, band, slack, smooth, min_drop, prof,
                   shadow_rows=0, shadow_w=0.0):
    """Shift (in full-res pixels along the unit direction (ua, ur) in (A-scan, row)) of the tip end.

    Samples, along the line from ``-search_px`` to ``+search_px`` around the coarse tip, the needle's bright top
    band (brightest ``band``-row mean within +/- ``slack`` rows) and, with ``shadow_rows`` > 0, the mean of
    ``shadow_rows`` rows starting ``band + slack`` rows below the line (the needle's shadow, which ends at the
    tip: in tissue the strongest cue, where the band's contrast to the bright retina beyond the tip is weak).
    Returns the position of the largest step score (band drop + ``shadow_w`` x shadow rise, each the mean of
    ``smooth`` samples up to k minus the mean after), sub-pixel by a parabola; NaN when the score is below
    ``min_drop`` or the samples leave the volume. ``prof``: work buffer of >= 2 * (2*search_px+1) floats.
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
